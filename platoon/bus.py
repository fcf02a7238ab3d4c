"""Zenoh plumbing: configs that stay on loopback, a router, and a node's session.

Rules (zenoh-python): subscribers use FIFO channels, or callbacks that only hand the sample on
(:class:`Inbox`), never callbacks that call Zenoh or block; sessions are closed explicitly.  Multicast and gossip scouting are always off, so a session only
talks to the endpoints it is given.
"""

from __future__ import annotations

import json
import queue
import socket
from typing import Iterable

import zenoh

__all__ = ["free_port", "make_config", "open_router", "open_client", "Inbox", "Node"]


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on ``host`` a moment ago."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def make_config(mode: str, listen: Iterable[str] = (), connect: Iterable[str] = ()) -> zenoh.Config:
    """A Zenoh config with scouting off and only the given endpoints."""
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return c


def open_router(endpoint: str) -> zenoh.Session:
    """A router session listening on ``endpoint`` (e.g. ``tcp/127.0.0.1:7447``)."""
    return zenoh.open(make_config("router", listen=[endpoint]))


def open_client(endpoint: str) -> zenoh.Session:
    """A client session connected to the router at ``endpoint``."""
    return zenoh.open(make_config("client", connect=[endpoint]))


class Inbox:
    """Samples of several subscriptions in one queue, to wait on all of them with a timeout.

    A FIFO channel can only be polled or waited on without a timeout; a node that must wait
    for "a command or a stop request, at most this long" would spin.  Here the subscriptions'
    callbacks put ``(key, payload)`` on a queue and :meth:`get` blocks on it.  Samples of one
    key keep their order; zenoh-python runs each subscription's callback on a thread of its
    own, so samples of different keys may come in another order than they were sent.
    """

    def __init__(self) -> None:
        self._q: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()

    def _push(self, sample) -> None:
        self._q.put((str(sample.key_expr), sample.payload.to_bytes()))

    def get(self, timeout: float | None = None) -> tuple[str, bytes] | None:
        """The next ``(key, payload)``, or None after ``timeout`` seconds (None: wait for ever)."""
        try:
            return self._q.get(timeout=None if timeout is None else max(timeout, 0.0))
        except queue.Empty:
            return None

    def try_get(self) -> tuple[str, bytes] | None:
        """The next ``(key, payload)`` if one is waiting, else None."""
        try:
            return self._q.get_nowait()
        except queue.Empty:
            return None


class Node:
    """A session with publishers and FIFO subscribers declared once, closed together.

    Parameters
    ----------
    endpoint : str
        The router to connect to.
    name : str
        Node name, for its liveliness token under ``alive/<name>``.
    keys : platoon.messages.Keys
    """

    def __init__(self, endpoint: str, name: str, keys) -> None:
        self.session = open_client(endpoint)
        self.keys = keys
        self.name = name
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._subs: list[zenoh.Subscriber] = []
        self.token = None

    def ready(self) -> None:
        """Declare the liveliness token: call it once every subscriber is declared.

        The world starts the clock when it sees every token; the router has the node's
        subscriptions by then (they went first on the same session), so no message is lost.
        """
        if self.token is None:
            self.token = self.session.liveliness().declare_token(self.keys.alive(self.name))

    def publisher(self, key: str) -> zenoh.Publisher:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            self._pubs[key] = pub
        return pub

    def put(self, key: str, payload: bytes) -> None:
        self.publisher(key).put(payload)

    def latest(self, key: str):
        """Answer queries on ``key`` with the newest payload put there by this node.

        A node that joins a run under way (a restarted one) asks for the tick it missed.  The
        callback only replies with bytes already in hand: no blocking, no other Zenoh call.
        """
        box: dict[str, bytes] = {}

        def answer(query) -> None:
            if "payload" in box:
                query.reply(key, box["payload"])

        self._subs.append(self.session.declare_queryable(key, answer))

        def put(payload: bytes) -> None:
            box["payload"] = payload
            self.put(key, payload)

        return put

    def fetch(self, key: str, timeout: float = 2.0) -> bytes | None:
        """The newest payload that a node serves on ``key`` (see :meth:`latest`), if any."""
        for reply in self.session.get(key, timeout=timeout):
            try:
                return reply.ok.payload.to_bytes()
            except Exception:  # noqa: BLE001 - an error reply
                continue
        return None

    def subscribe(self, key: str, size: int = 1 << 16) -> zenoh.Subscriber:
        sub = self.session.declare_subscriber(key, zenoh.handlers.FifoChannel(size))
        self._subs.append(sub)
        return sub

    def inbox(self, *keys: str) -> Inbox:
        """One :class:`Inbox` fed by a subscription to each of ``keys``."""
        box = Inbox()
        for key in keys:
            self._subs.append(self.session.declare_subscriber(key, box._push))
        return box

    def close(self) -> None:
        try:
            if self.token is not None:
                self.token.undeclare()
        except Exception:  # noqa: BLE001 - already gone with the session
            pass
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001
                pass
        for pub in self._pubs.values():
            try:
                pub.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self.session.close()
