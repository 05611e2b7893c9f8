"""The live view: the recorder's JSON channels served to Foxglove-compatible viewers while a run goes.

With ``foxglove_port`` (:class:`.opening.RecorderOptions`) the same JSON and derived channels
are also served on the Foxglove WebSocket protocol (``foxglove-sdk``) on 127.0.0.1.

Both subprotocol names
    foxglove-sdk 0.30 accepts only the subprotocol names ``foxglove.sdk.v1`` (and ``v1.1``);
    Lichtblick before December 2025 and older Foxglove Studio builds ask only for
    ``foxglove.websocket.v1``, the same protocol under its older name. The port viewers
    connect to is therefore a loopback proxy (:class:`SubprotocolProxy`) in front of the SDK's
    server: it renames ``foxglove.websocket.v1`` to ``foxglove.sdk.v1`` in the opening
    handshake (and back in the answer) and then passes the bytes through untouched.
What a viewer gets, whenever it connects
    Every derived channel is advertised when the server starts (:meth:`LiveView.announce`),
    the per-key JSON channels as they first carry a message. A viewer that subscribes late
    still gets the log history and the plots so far and the latest scene and ``world`` frame
    (:data:`KEEP`): they are sent again on that channel when it subscribes. (The SDK cannot
    send to one client only, so a viewer already subscribed sees that history twice.) Other
    channels are best effort: what was logged before a subscription is not sent.
Raw channels are not served (a viewer cannot use them).
"""

from __future__ import annotations

import json
import queue
import socket
import threading
import time
from collections import deque
from collections.abc import Mapping
from typing import Any

from deepteams.broker.recording.layout import (
    LOG_TOPIC,
    PLOT_CONSENSUS_TOPIC,
    PLOT_COST_TOPIC,
    PLOT_DEEP_TOPIC,
    PLOT_SOLVE_TOPIC,
    SCENE_TOPIC,
    SWARM_TOPIC,
    TF_TOPIC,
    TRAILS_TOPIC,
)

__all__ = ["LiveView", "SubprotocolProxy", "KEEP", "SDK_SUBPROTOCOL", "OLD_SUBPROTOCOL"]

SDK_SUBPROTOCOL = "foxglove.sdk.v1"
OLD_SUBPROTOCOL = "foxglove.websocket.v1"
_SDK_NAMES = (SDK_SUBPROTOCOL, "foxglove.sdk.v1.1")
_MAX_HEAD = 64 * 1024

KEEP: dict[str, int] = {
    LOG_TOPIC: 20_000, PLOT_DEEP_TOPIC: 20_000, PLOT_COST_TOPIC: 20_000, PLOT_SOLVE_TOPIC: 20_000,
    PLOT_CONSENSUS_TOPIC: 50_000, SCENE_TOPIC: 1, SWARM_TOPIC: 1, TRAILS_TOPIC: 1, TF_TOPIC: 1,
}
"""Per topic, how many of its latest messages a late subscriber is sent."""


class LiveView:
    """The recorder's JSON channels, served on the Foxglove WebSocket protocol (foxglove-sdk).

    Viewers connect to ``ws://127.0.0.1:<port>`` with either subprotocol name.
    """

    def __init__(self, port: int = 0, host: str = "127.0.0.1") -> None:
        import foxglove as sdk  # the foxglove-sdk package, not deepteams.broker.foxglove

        self._sdk = sdk
        self._context = sdk.Context()
        self._lock = threading.Lock()
        self._channels: dict[str, Any] = {}
        self._kept: dict[str, deque] = {}
        self._resend: queue.SimpleQueue = queue.SimpleQueue()
        self._server = sdk.start_server(name="deepteams", host="127.0.0.1", port=0,
                                        context=self._context, server_listener=_Listener(self))
        self.sdk_port: int = self._server.port
        try:
            self._proxy = SubprotocolProxy(host, port, self.sdk_port)
        except BaseException:
            self._server.stop()
            raise
        self.port: int = self._proxy.port
        self._worker = threading.Thread(target=self._resender, name="live-resend", daemon=True)
        self._worker.start()

    def announce(self, topic: str, name: str, schema: Mapping[str, Any]) -> None:
        """Advertise ``topic`` now, before its first message."""
        with self._lock:
            self._channel(topic, name, schema)

    def log(self, topic: str, name: str, schema: Mapping[str, Any], message: dict, log_time: int) -> None:
        with self._lock:
            channel = self._channel(topic, name, schema)
            kept = self._kept.get(topic)
            if kept is not None:
                kept.append((message, log_time))
            channel.log(message, log_time=log_time)

    def _channel(self, topic: str, name: str, schema: Mapping[str, Any]) -> Any:
        channel = self._channels.get(topic)
        if channel is None:
            data = json.dumps(schema, separators=(",", ":")).encode()
            channel = self._channels[topic] = self._sdk.Channel(
                topic, schema=self._sdk.Schema(name=name, encoding="jsonschema", data=data),
                message_encoding="json", context=self._context)
            if topic in KEEP:
                self._kept[topic] = deque(maxlen=KEEP[topic])
        return channel

    def _subscribed(self, topic: str) -> None:
        if topic in KEEP:
            self._resend.put(topic)

    def _resender(self) -> None:
        # Not in the SDK's callback: it runs while the subscription is being set up.
        while True:
            topic = self._resend.get()
            if topic is None:
                return
            channel = self._channels.get(topic)
            deadline = time.monotonic() + 1.0  # the subscription may still be on its way in
            while channel is not None and not channel.has_sinks() and time.monotonic() < deadline:
                time.sleep(0.005)
            with self._lock:
                channel = self._channels.get(topic)
                for message, log_time in self._kept.get(topic, ()):
                    channel.log(message, log_time=log_time)

    def stop(self) -> None:
        self._proxy.stop()
        self._server.stop()
        self._resend.put(None)


class _Listener:
    """foxglove-sdk ServerListener: a subscription asks for the kept messages of its channel."""

    def __init__(self, view: LiveView) -> None:
        self._view = view

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self._view._subscribed(channel.topic)

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        pass


# --------------------------------------------------------------------------------------------
# The subprotocol proxy


def _read_head(sock: socket.socket) -> tuple[bytes, bytes]:
    """An HTTP head (through the blank line) and whatever came after it."""
    buf = b""
    while b"\r\n\r\n" not in buf:
        chunk = sock.recv(4096)
        if not chunk:
            raise ConnectionError("closed during the handshake")
        buf += chunk
        if len(buf) > _MAX_HEAD:
            raise ConnectionError("handshake head too long")
    end = buf.index(b"\r\n\r\n") + 4
    return buf[:end], buf[end:]


def rename_request(head: bytes) -> tuple[bytes, bool]:
    """The client's handshake with ``foxglove.websocket.v1`` asked as ``foxglove.sdk.v1``,
    unless it also offers a name the SDK knows; and whether it was renamed.

    >>> rename_request(b"GET / HTTP/1.1\\r\\nSec-WebSocket-Protocol: foxglove.websocket.v1\\r\\n\\r\\n")
    (b'GET / HTTP/1.1\\r\\nSec-WebSocket-Protocol: foxglove.sdk.v1\\r\\n\\r\\n', True)
    """
    lines = head.split(b"\r\n")
    offered: list[str] = []
    where: list[int] = []
    for n, line in enumerate(lines[1:], start=1):
        name, sep, value = line.partition(b":")
        if sep and name.strip().lower() == b"sec-websocket-protocol":
            offered += [p.strip() for p in value.decode("latin-1").split(",") if p.strip()]
            where.append(n)
    if any(p in _SDK_NAMES for p in offered) or OLD_SUBPROTOCOL not in offered:
        return head, False
    lines[where[0]] = f"Sec-WebSocket-Protocol: {SDK_SUBPROTOCOL}".encode()
    for n in reversed(where[1:]):
        del lines[n]
    return b"\r\n".join(lines), True


def rename_response(head: bytes) -> bytes:
    """The server's answer with the chosen ``foxglove.sdk.v1`` named ``foxglove.websocket.v1``."""
    lines = head.split(b"\r\n")
    for n, line in enumerate(lines):
        name, sep, value = line.partition(b":")
        if sep and name.strip().lower() == b"sec-websocket-protocol" and \
                value.strip().decode("latin-1") == SDK_SUBPROTOCOL:
            lines[n] = f"Sec-WebSocket-Protocol: {OLD_SUBPROTOCOL}".encode()
    return b"\r\n".join(lines)


class SubprotocolProxy:
    """A loopback TCP proxy to ``upstream_port`` that renames the WebSocket subprotocol
    ``foxglove.websocket.v1`` to ``foxglove.sdk.v1`` in the handshake (see the module doc)."""

    def __init__(self, host: str, port: int, upstream_port: int) -> None:
        self._upstream = upstream_port
        self._sock = socket.create_server((host, port))
        self._sock.settimeout(0.2)
        self.port: int = self._sock.getsockname()[1]
        self._stop = threading.Event()
        self._open: set[socket.socket] = set()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._accept, name="live-proxy", daemon=True)
        self._thread.start()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                client, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            client.settimeout(None)
            threading.Thread(target=self._serve, args=(client,), name="live-proxy-conn",
                             daemon=True).start()

    def _track(self, *socks: socket.socket) -> None:
        with self._lock:
            self._open.update(socks)

    def _serve(self, client: socket.socket) -> None:
        up = None
        try:
            up = socket.create_connection(("127.0.0.1", self._upstream), timeout=10)
            up.settimeout(None)
            self._track(client, up)
            head, rest = _read_head(client)
            head, renamed = rename_request(head)
            up.sendall(head + rest)
            answer, rest = _read_head(up)
            client.sendall((rename_response(answer) if renamed else answer) + rest)
        except OSError:
            for s in (client, up):
                if s is not None:
                    s.close()
            return
        t = threading.Thread(target=_pump, args=(up, client), name="live-proxy-down", daemon=True)
        t.start()
        _pump(client, up)
        t.join()
        for s in (client, up):
            s.close()
        with self._lock:
            self._open.difference_update((client, up))

    def stop(self) -> None:
        self._stop.set()
        self._sock.close()
        with self._lock:
            for s in list(self._open):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
        self._thread.join(timeout=5)


def _pump(src: socket.socket, dst: socket.socket) -> None:
    """Copy src to dst until src ends; then end dst's write side."""
    try:
        while True:
            data = src.recv(65536)
            if not data:
                break
            dst.sendall(data)
    except OSError:
        pass
    try:
        dst.shutdown(socket.SHUT_WR)
    except OSError:
        pass
