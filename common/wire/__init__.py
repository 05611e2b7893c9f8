"""The wire protocol: message records, their msgpack codec, and the Zenoh key expressions.

Three modules, one concept each: :mod:`.messages` (the records), :mod:`.codec` (their
msgpack codec, with its generated fast paths in :mod:`.fast`: the only msgpack user) and
:mod:`.keys` (the key expressions: the only place a key, or an access-control pattern, is
spelled). Everything is importable from here. Every message is a msgpack array
``[tag, version, sender, step, seq, stamp_ns, *fields]``: a type tag, the protocol version, the
sender id (-1 for the cloud server, -2 for the supervisor), the control step, a per-sender
sequence number and the sender's wall-clock timestamp in ns. New fields go at the end; a
message that lacks any field of its type, an unknown tag or another version is rejected.

Decoding validates everything before anything is used: a size cap before unpacking, the tag and
version, every field's type, vector lengths for this scenario, finite numbers, and that the
sender matches the key the message came on. Failures raise :class:`ProtocolError`.
"""

from deepteams.common.wire.codec import (
    decode,
    decode_round,
    encode,
    encode_round,
    is_stop,
    message_id,
    packed,
    rows,
)
from deepteams.common.wire.keys import Keys
from deepteams.common.wire.messages import (
    CLOUD,
    MAX_PAYLOAD,
    MESSAGE_TYPES,
    SUPERVISOR,
    VERSION,
    Batch,
    BatchRegister,
    Control,
    Deep,
    Event,
    Message,
    Params,
    Register,
    Report,
    Round,
    Shapes,
    State,
    newer_report,
    report_counts,
)

__all__ = [
    "VERSION", "MAX_PAYLOAD", "CLOUD", "SUPERVISOR", "Shapes", "Message", "Register", "Params",
    "State", "Deep", "Control", "Event", "Round", "Report", "encode", "decode", "Keys",
    "MESSAGE_TYPES", "rows", "encode_round", "decode_round", "message_id", "Batch", "BatchRegister",
    "packed", "is_stop", "newer_report", "report_counts",
]
