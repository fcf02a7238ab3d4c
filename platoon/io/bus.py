"""Zenoh plumbing: configs that stay on loopback, a router, and a node's session as a Bus.

Rules (zenoh-python): subscribers use FIFO channels, or callbacks that only hand the sample on
(:class:`~platoon.io.transport.Inbox`), never callbacks that call Zenoh or block; sessions are
closed explicitly.  Multicast and gossip scouting are always off, so a session only talks to
the endpoints it is given.  :class:`ZenohBus` implements :class:`platoon.io.transport.Bus`.
"""

from __future__ import annotations

import gc
import json
import logging
import socket
import time
from collections.abc import Callable, Iterable

import zenoh

from platoon.errors import UsageError
from platoon.io.messages import Keys
from platoon.io.transport import Inbox, Sample

__all__ = [
    "free_port", "make_config", "open_router", "open_client", "Inbox", "ZenohBus", "read_sent", "sent_line",
]  # fmt: skip

log = logging.getLogger(__name__)

#: How long [s] a node keeps trying to reach its router before it gives up.
CONNECT_TIMEOUT = 5.0


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on ``host`` a moment ago."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def make_config(
    mode: str,
    listen: Iterable[str] = (),
    connect: Iterable[str] = (),
    *,
    auth: dict[str, str] | None = None,
    acl: dict | None = None,
    tls: dict | None = None,
    timestamped: bool = False,
) -> zenoh.Config:
    """A Zenoh config with scouting off (and no wait for it) and only the given endpoints.

    ``auth`` is the ``transport/auth/usrpwd`` section (a client's user and password, or a
    router's with its ``dictionary_file``); ``acl`` the router's ``access_control``
    (:mod:`platoon.io.auth`); ``tls`` the ``transport/link/tls`` section (:mod:`platoon.io.tls`);
    ``timestamped``: every sample stamped by the session's clock (what zenoh-ext's advanced
    publisher needs; the run's own nodes go without).
    """
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    # With scouting off there is nothing to wait for: a router's open otherwise waits out the
    # scouting delay (500 ms by default) before it returns.
    c.insert_json5("scouting/delay", "0")
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if auth is not None:
        c.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    if acl is not None:
        c.insert_json5("access_control", json.dumps(acl))
    if tls is not None:
        c.insert_json5("transport/link/tls", json.dumps(tls))
    if timestamped:
        c.insert_json5("timestamping/enabled", "true")
    return c


def open_router(
    endpoint: str,
    *,
    auth: dict[str, str] | None = None,
    acl: dict | None = None,
    tls: dict | None = None,
    also: Iterable[str] = (),
    timestamped: bool = False,
) -> zenoh.Session:
    """A router session listening on ``endpoint`` (e.g. ``tcp/127.0.0.1:7447``) and ``also``."""
    config = make_config(
        "router", listen=[endpoint, *also], auth=auth, acl=acl, tls=tls, timestamped=timestamped
    )
    return zenoh.open(config)


def open_client(
    endpoint: str, *, auth: dict[str, str] | None = None, tls: dict | None = None, timestamped: bool = False
) -> zenoh.Session:
    """A client session connected to the router at ``endpoint`` (``auth``: user and password)."""
    return zenoh.open(make_config("client", connect=[endpoint], auth=auth, tls=tls, timestamped=timestamped))


class _Subscription:
    """A FIFO subscriber whose samples come out as ``(key, payload)``."""

    def __init__(self, sub: zenoh.Subscriber) -> None:
        self._sub = sub

    def recv(self) -> Sample:
        s = self._sub.recv()
        return str(s.key_expr), s.payload.to_bytes()

    def try_recv(self) -> Sample | None:
        s = self._sub.try_recv()
        return None if s is None else (str(s.key_expr), s.payload.to_bytes())


class ZenohBus:
    """A node's Zenoh session: publishers and subscribers declared once, closed together.

    Parameters
    ----------
    endpoint : str
        The router to connect to.
    name : str
        Node name, for its liveliness token under ``alive/<name>``.
    keys : platoon.io.messages.Keys
    connect_timeout : float
        Seconds to keep trying to reach the router.
    auth : dict, optional
        ``{"user", "password"}`` the router knows this node by (a run with access control).
    tls : dict, optional
        The ``transport/link/tls`` section for a ``tls/`` endpoint (:func:`platoon.io.tls.client_tls`).
    timestamped : bool
        Stamp every sample with the session's clock (:func:`make_config`).
    """

    def __init__(
        self,
        endpoint: str,
        name: str,
        keys: Keys,
        connect_timeout: float = CONNECT_TIMEOUT,
        auth: dict[str, str] | None = None,
        tls: dict | None = None,
        timestamped: bool = False,
    ) -> None:
        # A node started by hand (on another host, say) may come up a moment before the run's
        # router listens: it keeps trying for a few seconds before it gives up.
        deadline = time.monotonic() + connect_timeout
        while True:
            try:
                self.session = open_client(endpoint, auth=auth, tls=tls, timestamped=timestamped)
                break
            except zenoh.ZError as exc:
                if time.monotonic() >= deadline:
                    log.debug("connect to %s: %s", endpoint, exc)
                    why = " (refused: wrong or missing credentials?)" if auth is not None else ""
                    raise UsageError(f"cannot connect to the router at {endpoint}{why}") from None
                time.sleep(0.1)
        self.keys = keys
        self.name = name
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._decls: list[zenoh.Subscriber | zenoh.Queryable] = []
        self.token: zenoh.LivelinessToken | None = None
        #: called once with this bus right after the token is declared (every subscription in)
        self.after_ready: Callable[[ZenohBus], None] | None = None
        #: what this node is (a ``node`` message), sent once before its first put; None: nothing
        self.announce: bytes | None = None
        #: messages put, per key (what the recording must hold: :func:`sent_line`)
        self.sent: dict[str, int] = {}
        #: where the counts go as the bus closes (a launched node's log); None: nowhere
        self.report: Callable[[str], object] | None = None

    def ready(self) -> None:
        """Declare the liveliness token: call it once every subscriber is declared.

        The world starts the clock when it sees every token; the router has the node's
        subscriptions by then (they went first on the same session), so no message is lost.
        What the node has built is first moved out of the garbage collector's way: a full
        collection walks every live object (numpy, Zenoh, ProxSuite: some hundred thousand),
        frozen ones are skipped, so a collection in the loop costs microseconds, not the
        milliseconds that show up as a late command.
        """
        if self.token is None:
            gc.collect()
            gc.freeze()
            self.token = self.session.liveliness().declare_token(self.keys.alive(self.name))
            if self.after_ready is not None:
                self.after_ready(self)

    def declare_publisher(self, key: str) -> None:
        """Declare a publisher on ``key`` now (see :meth:`put`)."""
        self._publisher(key)

    def _publisher(self, key: str) -> zenoh.Publisher:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            self._pubs[key] = pub
        return pub

    def put(self, key: str, payload: bytes) -> None:
        """Publish ``payload`` on ``key`` (blocking, never dropping, under congestion).

        The first put of a node with an :attr:`announce` sends that first, on ``node/<name>``:
        a node's first message comes after the recorder is up (the world waits for it before
        its first tick, and the others answer ticks), so the recording has it.
        """
        if self.announce is not None:
            note, self.announce = self.announce, None
            self._publisher(self.keys.node(self.name)).put(note)
            self.sent[self.keys.node(self.name)] = 1
        self._publisher(key).put(payload)
        self.sent[key] = self.sent.get(key, 0) + 1

    def serve_latest(self, key: str) -> Callable[[bytes], None]:
        """Answer queries on ``key`` with the newest payload put there by this node.

        A node that joins a run under way (a restarted one) asks for the tick it missed.  The
        callback only replies with bytes already in hand: no blocking, no other Zenoh call.
        """
        box: dict[str, bytes] = {}

        def answer(query: zenoh.Query) -> None:
            if "payload" in box:
                query.reply(key, box["payload"])

        self._decls.append(self.session.declare_queryable(key, answer))

        def put(payload: bytes) -> None:
            box["payload"] = payload
            self.put(key, payload)

        return put

    def fetch(self, key: str, timeout: float = 2.0) -> bytes | None:
        """The newest payload that a node serves on ``key`` (see :meth:`serve_latest`), if any."""
        for reply in self.session.get(key, timeout=timeout):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            log.debug("error reply on %s: %s", key, reply.err)
        return None

    def subscribe(self, key: str, size: int = 1 << 16) -> _Subscription:
        """A FIFO subscription to ``key`` holding up to ``size`` samples."""
        sub = self.session.declare_subscriber(key, zenoh.handlers.FifoChannel(size))
        self._decls.append(sub)
        return _Subscription(sub)

    def inbox(self, *keys: str) -> Inbox:
        """One :class:`Inbox` fed by a subscription to each of ``keys``."""
        box = Inbox()

        def push(sample: zenoh.Sample) -> None:
            box.push(str(sample.key_expr), sample.payload.to_bytes())

        for key in keys:
            self._decls.append(self.session.declare_subscriber(key, push))
        return box

    def wait_alive(
        self, names: list[str], timeout: float, until: Callable[[], bool] | None = None
    ) -> list[str]:
        """Wait until every named node holds its liveliness token; returns those still missing.

        A liveliness subscriber with history sees the tokens already declared and each new one
        as it comes, so this returns as soon as the last node is up, or as soon as ``until()``
        is true (a stop request: the run is over before it began).
        """
        prefix = self.keys.alive("")
        sub = self.session.liveliness().declare_subscriber(
            self.keys.alive("*"), zenoh.handlers.FifoChannel(1024), history=True
        )
        deadline = time.monotonic() + timeout
        missing = set(names)
        try:
            while missing and time.monotonic() < deadline:
                sample = sub.try_recv()
                if sample is None:
                    if until is not None and until():
                        break
                    time.sleep(0.002)
                    continue
                if sample.kind == zenoh.SampleKind.PUT:
                    missing.discard(str(sample.key_expr)[len(prefix) :])
        finally:
            sub.undeclare()
        return sorted(missing)

    def __enter__(self) -> ZenohBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare the token, subscriptions and publishers, then close the session."""
        things: list = ([self.token] if self.token is not None else []) + self._decls
        for thing in things + list(self._pubs.values()):
            try:
                thing.undeclare()
            except zenoh.ZError as exc:  # already gone with a session that broke
                log.debug("undeclare on closing: %s", exc)
        self.session.close()  # what was put is delivered (or the router is gone) by now
        if self.report is not None:
            self.report(sent_line(self.name, self.sent))


#: How a node's log line of its sent counts begins (:func:`sent_line`, :func:`read_sent`).
SENT_MARK = "platoon-sent "


def sent_line(name: str, sent: dict[str, int]) -> str:
    """The line a launched node ends its log with: the messages it put, per key."""
    return SENT_MARK + json.dumps({"node": name, "sent": sent}, separators=(",", ":")) + "\n"


def read_sent(log_text: str) -> dict[str, dict[str, int]]:
    """Node -> its sent counts, from a log's :func:`sent_line` lines (the newest per node wins)."""
    out: dict[str, dict[str, int]] = {}
    for line in log_text.splitlines():
        if line.startswith(SENT_MARK):
            try:
                msg = json.loads(line[len(SENT_MARK) :])
                out[str(msg["node"])] = {str(k): int(v) for k, v in msg["sent"].items()}
            except (ValueError, KeyError, TypeError, AttributeError):
                continue  # a line cut short by a kill: no counts from it
    return out
