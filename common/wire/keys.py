"""The Zenoh key expressions of a run: the only place a key is spelled."""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from deepteams.common.errors import ProtocolError
from deepteams.common.wire.messages import CLOUD, SUPERVISOR

__all__ = ["Keys"]

_RUN_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
_GROUP = re.compile(r"(0|[1-9][0-9]{0,8})-(0|[1-9][0-9]{0,8})")

@dataclass(frozen=True)
class Keys:
    """Zenoh key expressions of one run: everything lives under ``deepteams/<run>/``."""

    run: str
    root: str = field(init=False)

    def __post_init__(self) -> None:
        if not isinstance(self.run, str) or not _RUN_ID.fullmatch(self.run):
            raise ProtocolError(f"run id {self.run!r}: expected 1 to 128 letters, digits, '.', '_' or '-', "
                                "starting with a letter or digit (it is a Zenoh key chunk and a folder name)")
        object.__setattr__(self, "root", f"deepteams/{self.run}")

    @classmethod
    def of_root(cls, root: str) -> Keys:
        """The keys of the run whose root is ``root`` (``deepteams/<run>``)."""
        prefix = "deepteams/"
        if not root.startswith(prefix):
            raise ProtocolError(f"{root!r} is not a run's root (deepteams/<run>)")
        return cls(root[len(prefix):])

    def register(self, i: int) -> str:
        return f"{self.root}/agent/{i}/register"

    def state(self, i: int) -> str:
        return f"{self.root}/agent/{i}/state"

    def round(self, i: int) -> str:
        return f"{self.root}/agent/{i}/round"

    # -- a group of agents a..b (``--agents-per-process``): one identity, one subtree
    @staticmethod
    def group_name(a: int, b: int) -> str:
        """``a-b``: the group of agents a..b (inclusive), in its keys and its journal's name."""
        return f"{a}-{b}"

    def batch(self, a: int, b: int) -> str:
        return f"{self.root}/group/{a}-{b}/batch"

    def group_register(self, a: int, b: int) -> str:
        return f"{self.root}/group/{a}-{b}/register"

    def group_report(self, a: int, b: int) -> str:
        return f"{self.root}/group/{a}-{b}/report"

    def group_tree(self, a: int | None = None, b: int | None = None) -> str:
        """Everything group a..b publishes (``None``: every group's)."""
        return f"{self.root}/group/**" if a is None else f"{self.root}/group/{a}-{b}/**"

    @property
    def all_batches(self) -> str:
        return f"{self.root}/group/*/batch"

    @property
    def all_group_registers(self) -> str:
        return f"{self.root}/group/*/register"

    @property
    def all_group_reports(self) -> str:
        return f"{self.root}/group/*/report"

    def group_of(self, key: str) -> tuple[int, int] | None:
        """(a, b) of a group's key (``group/a-b/...`` or ``alive/a-b``), None for any other key
        of this run; ProtocolError for a malformed group name."""
        prefix = self.root + "/"
        if not key.startswith(prefix):
            return None
        parts = key[len(prefix):].split("/")
        if len(parts) < 2 or parts[0] not in ("group", "alive"):
            return None
        if parts[0] == "alive" and "-" not in parts[1]:
            return None
        m = _GROUP.fullmatch(parts[1])
        if m is None or int(m.group(1)) > int(m.group(2)):
            raise ProtocolError(f"key {key!r}: {parts[1]!r} is not a group a-b of agent ids (a <= b)")
        return int(m.group(1)), int(m.group(2))

    def result(self, i: int) -> str:
        """Where a consensus peer across hosts answers the broker's query for its result."""
        return f"{self.root}/agent/{i}/result"

    def report(self, i: int) -> str:
        return f"{self.root}/cloud/report" if i == CLOUD else f"{self.root}/agent/{i}/report"

    def event(self, sender: int) -> str:
        return f"{self.root}/event/{_who(sender)}"

    @property
    def params(self) -> str:
        return f"{self.root}/cloud/params"

    @property
    def deep(self) -> str:
        return f"{self.root}/cloud/deep"

    def ctl(self, command: str) -> str:
        return f"{self.root}/ctl/{command}"

    def alive(self, i: int | str) -> str:
        return f"{self.root}/alive/{i}"

    @property
    def recorder_alive(self) -> str:
        """The recorder's liveliness token: processes that serve their journals (across hosts)
        stay up while it is there (deepteams.common.runtime.journal_service.linger)."""
        return f"{self.root}/recorder/alive"

    @property
    def collector_alive(self) -> str:
        """The consensus broker's liveliness token across hosts, declared once its subscriptions
        are in place (broker/collector.py): a peer takes no step before it sees it
        (consensus.node.Node.wait_for_broker)."""
        return f"{self.root}/collector/alive"

    @property
    def all(self) -> str:
        return f"{self.root}/**"

    @property
    def all_registers(self) -> str:
        return f"{self.root}/agent/*/register"

    @property
    def all_states(self) -> str:
        return f"{self.root}/agent/*/state"

    @property
    def all_alive(self) -> str:
        return f"{self.root}/alive/*"

    @property
    def all_reports(self) -> str:
        return f"{self.root}/agent/*/report"

    # -- key expressions of whole subtrees (subscriptions and the access control's rules)
    def agent_tree(self, i: int | str | None = None) -> str:
        """Everything agent i publishes (``None``: every agent's)."""
        return f"{self.root}/agent/**" if i is None else f"{self.root}/agent/{i}/**"

    def agent_prefix(self, i: int) -> str:
        """The prefix of agent i's keys."""
        return f"{self.root}/agent/{i}/"

    def tree(self, part: str) -> str:
        """``cloud``, ``ctl``, ``event`` or ``alive``: the subtree under ``<root>/<part>``."""
        if part not in ("cloud", "ctl", "event", "alive"):
            raise ValueError(f"no subtree {part!r} in a run's keys")
        return f"{self.root}/{part}/**"

    @property
    def server_trees(self) -> list[str]:
        """What the cloud server publishes on: its own keys, the controls and the events."""
        return [self.tree("cloud"), self.tree("ctl"), self.tree("event")]

    # -- caches of late joiners (Zenoh's advanced pub/sub: queryables under ``@adv``)
    @property
    def history(self) -> str:
        """The recorder's history query: every cache of the run."""
        return f"{self.root}/**/@adv/**"

    @staticmethod
    def adv(key: str) -> str:
        """The cache queryables of the publishers on ``key`` (a key or a subtree)."""
        return f"{key}/@adv/**"

    @staticmethod
    def restored(key: str) -> str:
        """The queryable of a restarted process's journaled samples of ``key``."""
        return f"{key}/@adv/restored"

    def process_cache(self, zid: str) -> str:
        """A group process's one cache queryable, where :attr:`history` meets it."""
        return f"{self.root}/@adv/process/{zid}"

    def sender_of(self, key: str) -> int:
        """The sender id a key belongs to; ProtocolError for keys outside this run."""
        prefix = self.root + "/"
        if not key.startswith(prefix):
            raise ProtocolError(f"key {key!r} is not under {self.root}")
        parts = key[len(prefix):].split("/")
        if parts[0] == "group" or (parts[0] == "alive" and len(parts) == 2 and "-" in parts[1]):
            group = self.group_of(key)
            if group is not None:  # a group speaks as its first agent
                return group[0]
        if parts[0] in ("agent", "alive") and len(parts) >= 2:
            try:
                return int(parts[1])
            except ValueError as exc:
                raise ProtocolError(f"key {key!r}: agent id {parts[1]!r} is not an integer") from exc
        if parts[0] == "cloud":
            return CLOUD
        if parts[0] == "ctl":
            return SUPERVISOR
        if parts[0] == "event" and len(parts) == 2:
            if parts[1].isdigit():
                return int(parts[1])
            named = {"cloud": CLOUD, "supervisor": SUPERVISOR}
            if parts[1] in named:
                return named[parts[1]]
        raise ProtocolError(f"key {key!r} is not a deepteams key")


def _who(sender: int) -> str:
    return {CLOUD: "cloud", SUPERVISOR: "supervisor"}.get(sender, str(sender))
