"""Zenoh configuration for secure runs: mutual TLS links and access control by certificate name.

Two pieces, both plain dicts (JSON-able) so they can be inspected, logged and tested:

- :func:`tls_config` is ``transport/link/tls`` for one role (``server``, ``recorder``,
  ``agent-<i>``): the run's CA as the only trust root, the role's certificate and key on both the
  listening and the connecting side, client certificates required (``enable_mtls``) and the server
  name checked against the certificate on connect.
- :func:`router_access_control` is ``access_control`` for the cloud server's router,
  :func:`peer_access_control` the one of a consensus peer, and
  :func:`consensus_router_access_control` the one of the router of a consensus run across
  hosts (``deepteams broker --mode consensus``), through which every peer's links go. Default
  deny; one subject per certificate common name; each subject gets exactly the messages its
  role sends (``ingress``) and receives (``egress``).

:func:`apply_tls` and :func:`apply_access_control` insert them into a ``zenoh.Config`` (or a dict
of the same shape) built by :func:`deepteams.common.runtime.bus.make_config`; :func:`secure_config` does
both. Endpoints must be ``tls/HOST:PORT``; :func:`tls_endpoint` converts a ``tcp/`` one.

Facts of the Zenoh ACL that shape the rules (measured with the eclipse-zenoh wheel):

- a subscription wider than what the rules allow is denied outright, not narrowed, so each
  role's ``declare_subscriber`` rule names exactly what it subscribes to;
- under ``default_permission: "deny"`` egress is filtered too: every message the router forwards
  to a receiver (samples, subscriber declarations, liveliness tokens) needs an ``egress`` allow
  for that receiver's subject;
- the answers to a liveliness query (the recorder's, at start) travel as ``liveliness_token``
  messages, so the egress ``liveliness_token`` allow covers them; no ``reply`` rule is needed;
- a client's declared publisher sends only while it knows of a matching subscriber
  (write-side filtering): without the subscriber declarations of the server and the recorder
  (egress ``declare_subscriber``) an agent's publisher lets only its first put through, so
  agents receive those declarations (the key expressions the server and recorder subscribe
  to; nothing secret);
- only TLS (or QUIC) links carry a certificate common name; a subject with
  ``cert_common_names`` never matches a TCP link, so a plain TCP client gets nothing through.

- the publishers' caches (``deepteams.common.runtime.bus.Outbox``: Zenoh advanced publishers) are
  queryables on ``<key>/@adv/pub/<zid>/<eid>/...``; a recorder's history query is a ``query``
  on ``deepteams/<run>/**/@adv/**`` (parameters ``_max=N;_anyke``) and its answers are
  ``reply`` messages on the publication keys. ``**`` never matches a chunk starting with ``@``,
  so these need rules of their own (:func:`_cache_rules`): each sender may declare the cache
  queryables of its own keys and reply on its own keys; only the recorder may send the query;
  senders receive it (a query carries nothing but its key) and nobody but the recorder
  receives queryable declarations or replies. No liveliness is involved (publisher and
  subscriber detection are off).

Key layout (``deepteams.common.wire.Keys``): ``deepteams/<run>/agent/<i>/{register,state,round,
report}``, ``alive/<i>`` (liveliness), ``cloud/{params,deep,report}``, ``ctl/<command>``,
``event/<who>``. The recorder publishes nothing (it only subscribes and queries the caches),
so no rule lets it put.

:class:`Security` bundles what one process needs (certificates directory, role, optional access
control) and applies it to the config the process builds; the runtime's options carry one.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from deepteams.common.errors import ConfigError
from deepteams.common.runtime.journal_service import journal_access_rules
from deepteams.common.security.certs import RECORDER, SERVER, agent_role, cert_path, group_role, key_path

__all__ = ["tls_config", "apply_tls", "router_access_control", "peer_access_control",
           "consensus_router_access_control",
           "recorder_access_control", "apply_access_control", "secure_config", "tls_endpoint",
           "check_certs", "role_of_agent", "plain_endpoint", "Security", "ALL_MESSAGES"]

ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")


def role_of_agent(i: int) -> str:
    return agent_role(i)


def check_certs(certs_dir: str | Path, role: str) -> None:
    """ConfigError naming ``--certs`` unless the CA and the role's certificate and key are there
    and fit: the certificate is ``role``'s (its common name), valid now, issued by this CA, and
    the key is its own. Checked before connecting: Zenoh would only say "Unable to connect",
    and a certificate of another identity would connect and have every publication denied."""
    d = Path(certs_dir)
    for p in (cert_path(d, "ca"), cert_path(d, role), key_path(d, role)):
        if not p.is_file():
            raise ConfigError("--certs", f"{p} is missing (make the certificates with "
                                         f"'deepteams certs {d} --n N')")
    import datetime as dt

    from cryptography import x509
    from cryptography.hazmat.primitives import serialization
    from cryptography.x509.oid import NameOID

    def load(path: Path) -> x509.Certificate:
        try:
            return x509.load_pem_x509_certificate(path.read_bytes())
        except (OSError, ValueError) as exc:
            raise ConfigError("--certs", f"{path} is not a PEM certificate ({exc})") from None

    ca, cert = load(cert_path(d, "ca")), load(cert_path(d, role))
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    cn = str(names[0].value) if names else ""
    where = cert_path(d, role)
    if cn != role:
        raise ConfigError("--certs", f"{where} is the certificate of {cn or 'no one'!r}, expected {role!r}")
    now = dt.datetime.now(dt.UTC)
    for what, c, path in (("the CA's", ca, cert_path(d, "ca")), (f"{role}'s", cert, where)):
        if now < c.not_valid_before_utc:
            raise ConfigError("--certs", f"{path}: {what} certificate is not valid before "
                                         f"{c.not_valid_before_utc:%Y-%m-%d %H:%M} UTC "
                                         "(check this host's clock)")
        if now > c.not_valid_after_utc:
            raise ConfigError("--certs", f"{path}: {what} certificate expired on "
                                         f"{c.not_valid_after_utc:%Y-%m-%d %H:%M} UTC; make new ones")
    try:
        cert.verify_directly_issued_by(ca)
    except Exception as exc:  # noqa: BLE001 - cryptography's InvalidSignature, ValueError, TypeError
        raise ConfigError("--certs", f"{where} was not issued by the CA {cert_path(d, 'ca')} "
                                     f"({type(exc).__name__}): certificates of another run?") from None
    try:
        key = serialization.load_pem_private_key(key_path(d, role).read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as exc:
        raise ConfigError("--certs", f"{key_path(d, role)} is not a PEM private key ({exc})") from None
    pem = serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
    if key.public_key().public_bytes(*pem) != cert.public_key().public_bytes(*pem):
        raise ConfigError("--certs", f"{key_path(d, role)} is not the key of {where}")


def tls_config(certs_dir: str | Path, role: str, *, mtls: bool = True,
               verify_name: bool = True) -> dict[str, Any]:
    """``transport/link/tls`` for ``role``: CA, own certificate/key on both sides, mutual TLS.

    The same certificate serves to listen and to connect (it has serverAuth and clientAuth),
    so one block fits a router, a client and a peer. Paths are made absolute: Zenoh resolves
    them when the session opens, possibly after the process changed directory.
    """
    check_certs(certs_dir, role)
    d = Path(certs_dir).resolve()
    cert, key = str(cert_path(d, role)), str(key_path(d, role))
    return {
        "root_ca_certificate": str(cert_path(d, "ca")),
        "listen_certificate": cert,
        "listen_private_key": key,
        "connect_certificate": cert,
        "connect_private_key": key,
        "enable_mtls": bool(mtls),
        "verify_name_on_connect": bool(verify_name),
        "close_link_on_expiration": True,
    }


def _insert(conf: Any, path: str, value: Any) -> Any:
    if isinstance(conf, dict):
        node = conf
        *parents, last = path.split("/")
        for part in parents:
            node = node.setdefault(part, {})
        node[last] = value
    else:
        conf.insert_json5(path, json.dumps(value))
    return conf


def apply_tls(conf: Any, certs_dir: str | Path, role: str, **kwargs: Any) -> Any:
    """Insert :func:`tls_config` into ``conf`` (a ``zenoh.Config`` or a nested dict); returns it."""
    return _insert(conf, "transport/link/tls", tls_config(certs_dir, role, **kwargs))


def apply_access_control(conf: Any, acl: Mapping[str, Any]) -> Any:
    """Insert an ``access_control`` block into ``conf``; returns it."""
    return _insert(conf, "access_control", dict(acl))


def tls_endpoint(endpoint: str, option: str = "--listen", *, strict: bool = False) -> str:
    """``tcp/HOST:PORT`` -> ``tls/HOST:PORT``; a ``tls/`` endpoint unchanged; anything else refused.

    ``strict``: refuse a ``tcp/`` endpoint too (ConfigError naming ``option``) instead of
    converting it, where a process was explicitly given one.
    """
    proto, sep, rest = endpoint.partition("/")
    if not sep or not rest or ":" not in rest:
        raise ConfigError(option, f"expected tls/HOST:PORT, found {endpoint!r}")
    endpoint_form(endpoint, option)
    if proto == "tls":
        return endpoint
    if proto == "tcp" and not strict:
        return f"tls/{rest}"
    raise ConfigError(option, f"a secure run needs tls/HOST:PORT endpoints, found {endpoint!r}")


class _Acl:
    """Builds rules/subjects/policies with unique ids."""

    def __init__(self) -> None:
        self.rules: list[dict] = []
        self.subjects: list[dict] = []
        self.policies: list[dict] = []

    def subject(self, cn: str) -> str:
        sid = f"cn:{cn}"
        if not any(s["id"] == sid for s in self.subjects):
            self.subjects.append({"id": sid, "cert_common_names": [cn]})
        return sid

    def allow(self, cn: str | Iterable[str], flow: str, messages: Iterable[str],
              key_exprs: Iterable[str]) -> None:
        """One rule for one subject, or for several (``cn`` a list: one rule, one policy)."""
        cns = [cn] if isinstance(cn, str) else list(cn)
        keys = sorted(set(key_exprs))
        msgs = list(messages)
        if not keys or not msgs or not cns:
            return
        rid = f"{cns[0] if len(cns) == 1 else 'all'}:{flow}:{len(self.rules)}"
        self.rules.append({"id": rid, "messages": msgs, "flows": [flow], "permission": "allow",
                           "key_exprs": keys})
        self.policies.append({"id": f"p:{rid}", "rules": [rid],
                              "subjects": [self.subject(c) for c in cns]})

    def block(self) -> dict[str, Any]:
        return {"enabled": True, "default_permission": "deny", "rules": self.rules,
                "subjects": self.subjects, "policies": self.policies}


def _cache_rules(acl: _Acl, K: Any, senders: dict[str, list[str]], recorder: bool,
                 *, queried: Iterable[str] | None = None) -> None:
    """The publishers' caches (see the module docstring): ``senders`` maps a subject to the
    key expressions it publishes on; each may declare their cache queryables and reply on them,
    and receives the recorder's query; the recorder (when ``recorder``) may query and receives
    the declarations and replies of ``queried`` (default: the whole run)."""
    for cn, keys in senders.items():
        acl.allow(cn, "ingress", ["declare_queryable"], [K.adv(k) for k in keys])
        acl.allow(cn, "ingress", ["reply"], [*keys, *(K.adv(k) for k in keys)])
    if senders:
        acl.allow(list(senders), "egress", ["query"], [K.history])
    if recorder:
        answers = list(queried) if queried is not None else [K.all]
        acl.allow(RECORDER, "ingress", ["query"], [K.history])
        acl.allow(RECORDER, "egress", ["declare_queryable"], [K.adv(k) for k in answers])
        acl.allow(RECORDER, "egress", ["reply"], [*answers, *(K.adv(k) for k in answers)])


def _keys(run: str) -> Any:
    """The run's :class:`~deepteams.common.wire.Keys` (validates the run id: no wildcards or
    slashes): every pattern of the rules below is one of its builders."""
    from deepteams.common.wire import Keys

    return Keys(run)


def router_access_control(run: str, n: int, *, recorder: bool = True, server_remote: bool = True,
                          groups: Iterable[tuple[int, int]] = ()) -> dict[str, Any]:
    """``access_control`` for the router that the cloud server opens (default deny).

    - ``agent-<i>`` may put only on ``agent/<i>/**``, declare only the liveliness token
      ``alive/<i>``, subscribe only to ``cloud/**`` and ``ctl/**``, and receives only those;
    - ``server`` (when it is a client of another router, ``server_remote``) may put on
      ``cloud/**``, ``ctl/**``, ``event/**``, subscribe to ``agent/**`` and ``alive/**``;
    - ``recorder`` may subscribe to everything of the run (samples and liveliness) and put
      nothing (it publishes no key).

    - ``group-<a>-<b>`` (a batched group, agents/batch.py) may put only on ``group/<a>-<b>/**``
      and declare only its token ``alive/<a>-<b>``: it speaks for its own agents and no others
      (the server checks that a batch's rows are the group's count and its partial their sum);
      it subscribes and receives as an agent does.

    The rules every agent shares (its subscriptions, what it receives) are one rule each with
    all agent subjects, so the block grows by two rules per agent (and per group).

    The server's own session inside the router is local: the ACL filters links only, so its
    puts reach the agents through the agents' egress rules.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError("--n", f"expected a number of agents >= 1, found {n!r}")
    K = _keys(run)
    acl = _Acl()
    cloud_in = [K.tree("cloud"), K.tree("ctl")]
    groups = list(groups)
    for a, b in groups:
        if not 0 <= a <= b < n:
            raise ConfigError("--groups", f"group {a}-{b}: expected a range a <= b of ids 0..{n - 1}")
    # An agent of a batched group speaks only through its group's identity: its own would let
    # one registration as a single agent lock the group out (the server refuses the overlap).
    grouped = {i for a, b in groups for i in range(a, b + 1)}
    singles = [i for i in range(n) if i not in grouped]
    agents = [agent_role(i) for i in singles]
    for i, cn in zip(singles, agents, strict=True):
        acl.allow(cn, "ingress", ["put"], [K.agent_tree(i)])
        acl.allow(cn, "ingress", ["liveliness_token"], [K.alive(i)])
    for a, b in groups:
        acl.allow(group_role(a, b), "ingress", ["put"], [K.group_tree(a, b)])
        acl.allow(group_role(a, b), "ingress", ["liveliness_token"], [K.alive(K.group_name(a, b))])
    senders = {cn: [K.agent_tree(i)] for i, cn in zip(singles, agents, strict=True)}
    senders.update({group_role(a, b): [K.group_tree(a, b)] for a, b in groups})
    agents = agents + [group_role(a, b) for a, b in groups]
    acl.allow(agents, "ingress", ["declare_subscriber"], cloud_in)
    acl.allow(agents, "egress", ["put"], cloud_in)
    # The subscriptions to the agents' keys (the server's, the recorder's) must reach them:
    # a client's publisher sends only while it knows a matching subscriber (write-side
    # filtering), so without these declarations only its first put would leave.
    acl.allow(agents, "egress", ["declare_subscriber"], [K.all])
    if server_remote:
        acl.allow(SERVER, "ingress", ["put"], K.server_trees)
        acl.allow(SERVER, "ingress", ["declare_subscriber"], [K.agent_tree(), K.group_tree()])
        acl.allow(SERVER, "ingress", ["declare_liveliness_subscriber", "liveliness_query"],
                  [K.tree("alive")])
        acl.allow(SERVER, "egress", ["put"], [K.agent_tree(), K.group_tree()])
        acl.allow(SERVER, "egress", ["liveliness_token"], [K.tree("alive")])
        acl.allow(SERVER, "egress", ["declare_subscriber"],
                  K.server_trees)
    if recorder:
        everything = [K.all]
        acl.allow(RECORDER, "ingress", ["declare_subscriber"], everything)
        acl.allow(RECORDER, "ingress", ["declare_liveliness_subscriber", "liveliness_query"],
                  [K.tree("alive")])
        acl.allow(RECORDER, "egress", ["put"], everything)
        acl.allow(RECORDER, "egress", ["liveliness_token"], [K.tree("alive")])
    if server_remote:
        senders[SERVER] = K.server_trees
    _cache_rules(acl, K, senders, recorder)
    # The journals (across hosts, deepteams.common.runtime.journal_service): each process serves
    # its own only, and only the recorder asks; while the recorder's token is there they stay.
    journals = {agent_role(i): [f"agent-{i}"] for i in singles}
    journals.update({group_role(a, b): [f"agents-{a}-{b}"] for a, b in groups})
    if server_remote:
        journals[SERVER] = ["server"]
    journal_access_rules(acl, K, journals, recorder)
    if recorder:
        acl.allow(RECORDER, "ingress", ["liveliness_token"], [K.recorder_alive])
        acl.allow(agents, "ingress", ["declare_liveliness_subscriber", "liveliness_query"],
                  [K.recorder_alive])
        acl.allow(agents, "egress", ["liveliness_token"], [K.recorder_alive])
    return acl.block()


def peer_access_control(run: str, i: int, neighbours: Iterable[int], *,
                        recorder: bool = True) -> dict[str, Any]:
    """``access_control`` of consensus peer ``i``: neighbour ``j`` only on ``agent/<j>/**``.

    Each neighbour may put on its own ``agent/<j>/**``, declare its token ``alive/<j>``, subscribe
    to ``agent/<i>/**`` (peer ``i``'s rounds) and liveliness; peer ``i`` forwards to it only its
    own keys. The recorder may subscribe to everything and receives peer ``i``'s keys.
    """
    K = _keys(run)
    acl = _Acl()
    mine = [K.agent_tree(i)]
    for j in sorted(set(int(j) for j in neighbours) - {int(i)}):
        cn = agent_role(j)
        acl.allow(cn, "ingress", ["put"], [K.agent_tree(j)])
        acl.allow(cn, "ingress", ["liveliness_token"], [K.alive(j)])
        acl.allow(cn, "ingress", ["declare_subscriber"], mine)
        acl.allow(cn, "ingress", ["declare_liveliness_subscriber", "liveliness_query"],
                  [K.tree("alive")])
        acl.allow(cn, "egress", ["put"], mine)
        acl.allow(cn, "egress", ["liveliness_token"], [K.alive(i)])
        acl.allow(cn, "egress", ["declare_subscriber"], [K.agent_tree(j)])
    if recorder:
        acl.allow(RECORDER, "ingress", ["declare_subscriber"], [K.all])
        acl.allow(RECORDER, "ingress", ["declare_liveliness_subscriber", "liveliness_query"],
                  [K.tree("alive")])
        acl.allow(RECORDER, "egress", ["put"], mine)
        acl.allow(RECORDER, "egress", ["liveliness_token"], [K.alive(i)])
    # Peer i's own caches (its session is local here): only the recorder queries them.
    _cache_rules(acl, K, {}, recorder, queried=mine)
    return acl.block()


def consensus_router_access_control(run: str, neighbours: Mapping[int, Iterable[int]], *,
                                    recorder: bool = True) -> dict[str, Any]:
    """``access_control`` of the router of ``deepteams broker --mode consensus`` (default deny),
    through which every consensus link of a multi-host run goes (``neighbours``: agent -> its
    neighbours in the graph, every agent of the team a key).

    - ``agent-<i>`` may put only on ``agent/<i>/**`` and declare only its token ``alive/<i>``;
      it may subscribe only to its neighbours' rounds (``agent/<j>/round``) and the liveliness
      tokens, and receives only its neighbours' rounds and tokens;
    - it receives the subscriptions to its own keys (its neighbours', the broker's, a
      recorder's: write-side filtering, see the module docstring), the broker's liveliness
      token ``collector/alive`` (its subscriptions are in place: no step before it), the
      broker's query for its result (``agent/<i>/result``), on which alone it may declare a
      queryable and reply, and the broker's ``ctl/stop`` (when the run fails);
    - ``recorder``: as on the cloud server's router (:func:`router_access_control`).

    The broker's own session is local to the router: its subscriptions and its query are not
    filtered, what reaches it never crosses a link.
    """
    K = _keys(run)
    acl = _Acl()
    ids = sorted(int(i) for i in neighbours)
    if not ids or ids != list(range(len(ids))):
        raise ConfigError("--n", f"expected the neighbours of agents 0..n-1, found agents {ids[:5]}...")
    agents = [agent_role(i) for i in ids]
    for i in ids:
        cn = agent_role(i)
        nbrs = sorted(set(int(j) for j in neighbours[i]) - {i})
        result = K.result(i)
        acl.allow(cn, "ingress", ["put"], [K.agent_tree(i)])
        acl.allow(cn, "ingress", ["liveliness_token"], [K.alive(i)])
        acl.allow(cn, "ingress", ["declare_subscriber"], [K.round(j) for j in nbrs])
        acl.allow(cn, "egress", ["put"], [K.round(j) for j in nbrs])
        acl.allow(cn, "egress", ["liveliness_token"], [K.alive(j) for j in nbrs])
        acl.allow(cn, "ingress", ["declare_queryable", "reply"], [result])
        acl.allow(cn, "egress", ["query"], [result])
    acl.allow(agents, "ingress", ["declare_liveliness_subscriber", "liveliness_query"],
              [K.tree("alive"), K.collector_alive])
    acl.allow(agents, "egress", ["liveliness_token"], [K.collector_alive])  # the broker is ready
    acl.allow(agents, "egress", ["declare_subscriber"], [K.all])
    acl.allow(agents, "ingress", ["declare_subscriber"], [K.ctl("stop")])  # the broker's stop
    acl.allow(agents, "egress", ["put"], [K.ctl("stop")])
    if recorder:
        acl.allow(RECORDER, "ingress", ["declare_subscriber"], [K.all])
        acl.allow(RECORDER, "ingress", ["declare_liveliness_subscriber", "liveliness_query"],
                  [K.tree("alive")])
        acl.allow(RECORDER, "egress", ["put"], [K.all])
        acl.allow(RECORDER, "egress", ["liveliness_token"], [K.tree("alive")])
    _cache_rules(acl, K, {agent_role(i): [K.agent_tree(i)] for i in ids}, recorder)
    return acl.block()


def recorder_access_control(run: str, n: int) -> dict[str, Any]:
    """``access_control`` of the recorder when it is a consensus peer that every agent connects to.

    ``agent-<j>`` may put only on ``agent/<j>/**`` and declare only its token ``alive/<j>``; the
    recorder's own subscriptions (to the whole run and its liveliness) go out to every agent;
    nothing else crosses (the recorder publishes nothing).
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError("--n", f"expected a number of agents >= 1, found {n!r}")
    K = _keys(run)
    acl = _Acl()
    agents = [agent_role(j) for j in range(n)]
    for j, cn in enumerate(agents):
        acl.allow(cn, "ingress", ["put"], [K.agent_tree(j)])
        acl.allow(cn, "ingress", ["liveliness_token"], [K.alive(j)])
    acl.allow(agents, "egress", ["declare_subscriber"], [K.all])
    acl.allow(agents, "egress", ["declare_liveliness_subscriber", "liveliness_query"],
              [K.tree("alive")])
    # The recorder's own session is local here: its query goes out to each agent's caches.
    _cache_rules(acl, K, {cn: [K.agent_tree(j)] for j, cn in enumerate(agents)}, False)
    return acl.block()


def secure_config(conf: Any, certs_dir: str | Path, role: str,
                  acl: Mapping[str, Any] | None = None) -> Any:
    """TLS for ``role`` and, when given, an access-control block, inserted into ``conf``."""
    apply_tls(conf, certs_dir, role)
    if acl is not None:
        apply_access_control(conf, acl)
    return conf


_HOST_PORT = ("tcp", "udp", "tls", "quic", "ws")  # protocols whose address is HOST:PORT


def endpoint_form(endpoint: str, option: str = "--listen") -> str:
    """ConfigError naming ``option`` unless ``endpoint`` has Zenoh's form PROTOCOL/ADDRESS (and a
    port in 0..65535 where the address is HOST:PORT): checked before any process starts, where
    Zenoh's own error came from a child, after the run directory was taken."""
    proto, sep, rest = endpoint.partition("/")
    address = rest.split("?", 1)[0].split("#", 1)[0]
    if not (sep and address and proto and proto.replace("-", "").isalnum()):
        raise ConfigError(option, f"expected an endpoint PROTOCOL/ADDRESS such as tcp/127.0.0.1:7447, "
                                  f"found {endpoint!r}")
    if proto in _HOST_PORT:
        host, colon, port = address.rpartition(":")
        if not (colon and host and port.isdigit() and int(port) <= 65535):
            raise ConfigError(option, f"expected {proto}/HOST:PORT with a port in 0..65535, "
                                      f"found {endpoint!r}")
    return endpoint


def plain_endpoint(endpoint: str, option: str = "--listen") -> str:
    """ConfigError naming ``option`` when a run without certificates is given a ``tls/`` endpoint,
    or anything not of an endpoint's form (:func:`endpoint_form`)."""
    endpoint_form(endpoint, option)
    if endpoint.startswith("tls/"):
        raise ConfigError(option, f"{endpoint!r} is a TLS endpoint: give --certs DIR (or run "
                                  "with --secure) to use it")
    return endpoint


@dataclass(frozen=True)
class Security:
    """What one process needs for a secure session: the certificates, its role, its ACL (if any)."""

    certs: Path
    role: str
    acl: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        check_certs(self.certs, self.role)

    def apply(self, conf: Any) -> Any:
        """TLS for the role (and the access control, when set) inserted into ``conf``."""
        return secure_config(conf, self.certs, self.role, self.acl)
