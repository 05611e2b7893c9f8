"""The live view: the recorder's JSON channels served to Foxglove while a run goes.

With ``foxglove_port`` (:class:`.recorder.RecorderOptions`) the same JSON and derived channels
are also served on the Foxglove WebSocket protocol (``foxglove-sdk``) on 127.0.0.1, for watching
a run while it goes. It is best effort: messages logged before a client subscribed are not sent
to it.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

__all__ = ["LiveView"]


class LiveView:
    """The recorder's JSON channels, served on the Foxglove WebSocket protocol (foxglove-sdk).

    Foxglove (app or web) connects to ``ws://127.0.0.1:<port>``; channels are advertised as
    they first carry a message. Raw channels are not served (Foxglove cannot use them).
    """

    def __init__(self, port: int = 0, host: str = "127.0.0.1") -> None:
        import foxglove as sdk  # the foxglove-sdk package, not deepteams.broker.foxglove

        self._sdk = sdk
        self._context = sdk.Context()
        self._server = sdk.start_server(name="deepteams", host=host, port=port, context=self._context)
        self.port: int = self._server.port
        self._channels: dict[str, Any] = {}

    def log(self, topic: str, name: str, schema: Mapping[str, Any], message: dict, log_time: int) -> None:
        channel = self._channels.get(topic)
        if channel is None:
            data = json.dumps(schema, separators=(",", ":")).encode()
            channel = self._channels[topic] = self._sdk.Channel(
                topic, schema=self._sdk.Schema(name=name, encoding="jsonschema", data=data),
                message_encoding="json", context=self._context)
        channel.log(message, log_time=log_time)

    def stop(self) -> None:
        self._server.stop()
