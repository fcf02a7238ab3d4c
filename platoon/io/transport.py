"""The bus a node talks to, as an interface, and an in-memory bus that plays the other end.

A node's logic (``agents.<kind>.run``) sees only :class:`Bus`: put bytes on a key, subscribe to a
key expression, serve the newest value of a key to late joiners, wait for the other nodes.  The
node's shell wires it to Zenoh (:class:`platoon.io.bus.ZenohBus`); a test wires it to a
:class:`MemoryBus` on a :class:`MemoryRouter` and drives the node message by message, with no
router, no network and no other process (as dora's mock node or Gymnasium's env checker do).

Key expressions follow Zenoh's: ``*`` is one chunk (no ``/``), ``**`` any number of chunks.
Nothing here imports Zenoh.
"""

from __future__ import annotations

import queue
from collections import deque
from collections.abc import Callable
from typing import Protocol

__all__ = [
    "endpoint_host",
    "parse_address",
    "Sample",
    "Subscription",
    "Bus",
    "Inbox",
    "key_matches",
    "Drained",
    "MemoryRouter",
    "MemoryBus",
]

#: A message as a node sees it: the key it came on and its payload.
Sample = tuple[str, bytes]


class Subscription(Protocol):
    """Samples of one key expression, in the order they came."""

    def recv(self) -> Sample:
        """The next sample; blocks until there is one."""
        ...

    def try_recv(self) -> Sample | None:
        """The next sample if one is waiting, else None."""
        ...


class Inbox:
    """Samples of several subscriptions in one queue, to wait on all of them with a timeout.

    A node that must wait for "a command or a stop request, at most this long" would spin on
    separate channels.  Here the subscriptions put ``(key, payload)`` on one queue and
    :meth:`get` blocks on it.  Samples of one key keep their order; zenoh-python runs each
    subscription's callback on a thread of its own, so samples of different keys may come in
    another order than they were sent.
    """

    def __init__(self) -> None:
        self._q: queue.SimpleQueue[Sample] = queue.SimpleQueue()

    def push(self, key: str, payload: bytes) -> None:
        """Hand one sample in (from a subscription's callback)."""
        self._q.put((key, payload))

    def get(self, timeout: float | None = None) -> Sample | None:
        """The next ``(key, payload)``, or None after ``timeout`` seconds (None: wait for ever)."""
        try:
            return self._q.get(timeout=None if timeout is None else max(timeout, 0.0))
        except queue.Empty:
            return None

    def try_get(self) -> Sample | None:
        """The next ``(key, payload)`` if one is waiting, else None."""
        try:
            return self._q.get_nowait()
        except queue.Empty:
            return None


class Bus(Protocol):
    """What a node may do on the bus (one node: one bus, one liveliness name)."""

    def declare_publisher(self, key: str) -> None:
        """Declare a key this node will put on (ahead of time: the first put is then fast)."""
        ...

    def put(self, key: str, payload: bytes) -> None:
        """Publish ``payload`` on ``key``."""
        ...

    def subscribe(self, key: str, size: int = 1 << 16) -> Subscription:
        """A FIFO subscription to the key expression ``key``, holding up to ``size`` samples."""
        ...

    def inbox(self, *keys: str) -> Inbox:
        """One :class:`Inbox` fed by a subscription to each of ``keys``."""
        ...

    def serve_latest(self, key: str) -> Callable[[bytes], None]:
        """A put function for ``key`` whose newest payload is also served to queries."""
        ...

    def fetch(self, key: str, timeout: float = 2.0) -> bytes | None:
        """The newest payload some node serves on ``key`` (:meth:`serve_latest`), if any."""
        ...

    def ready(self) -> None:
        """Set-up is done (every subscription declared): declare the liveliness token."""
        ...

    def wait_alive(
        self, names: list[str], timeout: float, until: Callable[[], bool] | None = None
    ) -> list[str]:
        """Wait until every named node is ready; returns those still missing after ``timeout``.

        The wait also ends as soon as ``until()`` is true.
        """
        ...

    def close(self) -> None:
        """Undeclare everything and close the session."""
        ...

    def __enter__(self) -> Bus:
        """The bus itself (closed by ``__exit__``)."""
        ...

    def __exit__(self, *exc: object) -> None:
        """:meth:`close`."""
        ...


def key_matches(expr: str, key: str) -> bool:
    """Whether the concrete ``key`` matches the key expression ``expr`` (``*``, ``**``)."""
    return _match(expr.split("/"), key.split("/"))


def _match(pattern: list[str], chunks: list[str]) -> bool:
    if not pattern:
        return not chunks
    head, rest = pattern[0], pattern[1:]
    if head == "**":
        return any(_match(rest, chunks[i:]) for i in range(len(chunks) + 1))
    if not chunks:
        return False
    if head != "*" and head != chunks[0]:
        return False
    return _match(rest, chunks[1:])


class Drained(Exception):
    """A node blocked on an empty :class:`MemoryBus` and the test had nothing more to send."""


class _MemorySubscription:
    def __init__(self, router: MemoryRouter, expr: str, size: int) -> None:
        self.router, self.expr = router, expr
        self.samples: deque[Sample] = deque(maxlen=size)

    def try_recv(self) -> Sample | None:
        return self.samples.popleft() if self.samples else None

    def recv(self) -> Sample:
        while not self.samples:
            if not self.router.idle():
                raise Drained(f"nothing more on {self.expr}")
        return self.samples.popleft()


class _MemoryInbox(Inbox):
    def __init__(self, router: MemoryRouter) -> None:
        super().__init__()
        self.router = router

    def get(self, timeout: float | None = None) -> Sample | None:
        while True:
            item = self.try_get()
            if item is not None:
                return item
            if not self.router.idle():
                if timeout is None:
                    raise Drained("nothing more for the inbox")
                return None  # the test has nothing more: as a timeout would


class MemoryRouter:
    """The in-memory "network" that :class:`MemoryBus` nodes share.

    Parameters
    ----------
    on_idle : callable, optional
        Called with the router whenever a node waits on an empty subscription: the test's turn
        to play the other end (put what that node is waiting for).  It returns whether it put
        anything; when it did not, a blocking wait raises :class:`Drained` and a wait with a
        timeout returns None.

    Attributes
    ----------
    log : list of (str, bytes)
        Every put, in order, whoever made it.
    alive : set of str
        Names of the nodes that declared themselves ready.
    """

    def __init__(self, on_idle: Callable[[MemoryRouter], bool] | None = None) -> None:
        self.on_idle = on_idle
        self.log: list[Sample] = []
        self.alive: set[str] = set()
        self._subs: list[_MemorySubscription | tuple[str, Inbox]] = []
        self._served: dict[str, bytes] = {}

    def idle(self) -> bool:
        """Give the test its turn; returns whether it put anything."""
        return bool(self.on_idle(self)) if self.on_idle is not None else False

    def put(self, key: str, payload: bytes) -> None:
        """Deliver ``payload`` to every matching subscription (and log it)."""
        self.log.append((key, payload))
        for sub in self._subs:
            if isinstance(sub, tuple):
                if key_matches(sub[0], key):
                    sub[1].push(key, payload)
            elif key_matches(sub.expr, key):
                sub.samples.append((key, payload))

    def published(self, expr: str) -> list[bytes]:
        """Payloads put on keys matching ``expr``, in order."""
        return [p for k, p in self.log if key_matches(expr, k)]

    def bus(self, name: str) -> MemoryBus:
        """A new node endpoint called ``name``."""
        return MemoryBus(self, name)


class MemoryBus:
    """A :class:`Bus` on a :class:`MemoryRouter`: synchronous, single-threaded, deterministic."""

    def __init__(self, router: MemoryRouter, name: str) -> None:
        self.router, self.name = router, name
        self.declared: set[str] = set()
        self.closed = False

    def declare_publisher(self, key: str) -> None:
        """See :meth:`Bus.declare_publisher`."""
        self.declared.add(key)

    def put(self, key: str, payload: bytes) -> None:
        """See :meth:`Bus.put`."""
        self.router.put(key, payload)

    def subscribe(self, key: str, size: int = 1 << 16) -> _MemorySubscription:
        """See :meth:`Bus.subscribe`."""
        sub = _MemorySubscription(self.router, key, size)
        self.router._subs.append(sub)
        return sub

    def inbox(self, *keys: str) -> Inbox:
        """See :meth:`Bus.inbox`."""
        box = _MemoryInbox(self.router)
        for key in keys:
            self.router._subs.append((key, box))
        return box

    def serve_latest(self, key: str) -> Callable[[bytes], None]:
        """See :meth:`Bus.serve_latest`."""

        def put(payload: bytes) -> None:
            self.router._served[key] = payload
            self.put(key, payload)

        return put

    def fetch(self, key: str, timeout: float = 2.0) -> bytes | None:
        """See :meth:`Bus.fetch`."""
        return self.router._served.get(key)

    def ready(self) -> None:
        """See :meth:`Bus.ready`."""
        self.router.alive.add(self.name)

    def wait_alive(
        self, names: list[str], timeout: float, until: Callable[[], bool] | None = None
    ) -> list[str]:
        """See :meth:`Bus.wait_alive`."""
        return sorted(set(names) - self.router.alive)

    def close(self) -> None:
        """See :meth:`Bus.close`."""
        self.closed = True

    def __enter__(self) -> MemoryBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` as (host, port); ValueError for anything else (port 0: any free one)."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"expected HOST:PORT (e.g. 127.0.0.1:8765), got {text!r}")
    return host.strip("[]"), int(port)


def endpoint_host(endpoint: str) -> str:
    """The host of a Zenoh endpoint ``tcp/HOST:PORT`` or ``tls/HOST:PORT`` (IPv6 brackets off)."""
    return endpoint.split("/", 1)[-1].rsplit(":", 1)[0].strip("[]")
