"""The one-process engine's mechanism: a deterministic scheduler of nodes, and their in-process bus.

Every node of a run is a *task* (a greenlet) running its own code unchanged: a node blocks where
it would block on Zenoh (a ``recv``, an inbox ``get``, a wait for the others' liveliness), and the
:class:`Hub` runs the next task that can go on.  Tasks run one at a time, in the order they became
runnable (first in, first out), so a run is a function of its config and seed alone: no thread,
no lock, no wall time in any decision.  A wait with a timeout ends only when nothing else can run
and its deadline has come (then the hub really sleeps until it), which is when it would end on
Zenoh too.

:class:`LocalRouter` is the bus the tasks share.  Each node gets a :class:`LocalBus` that may put
only the keys its :class:`~platoon.io.graph.NodeSpec` declares, subscribe only to what it takes
and serve only what it serves (:class:`UndeclaredKey` otherwise): the node graph is checked on
every message.  Payloads are the same bytes the processes engine sends; nothing is shared by
reference but immutable bytes.
"""

from __future__ import annotations

import heapq
import itertools
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import greenlet

from platoon.io.graph import NodeSpec, RunGraph
from platoon.io.transport import Inbox, Sample, key_matches

__all__ = ["Hub", "LocalBus", "LocalRouter", "Task", "UndeclaredKey"]


class UndeclaredKey(Exception):
    """A node put, took or served a key its node of the graph does not declare (a bug)."""


@dataclass(eq=False)
class Task:
    """One node's greenlet, and how it ended (``code``: its return value; ``error``: what it raised)."""

    name: str
    run: Callable[[], Any]
    glet: Any = None
    code: Any = None
    error: BaseException | None = None
    done: bool = False
    #: woken since it last blocked (a second wake is a no-op)
    woken: bool = False
    #: the hub's deadline entry of its current wait, if it waits with a timeout
    entry: list | None = None
    #: it has given control back once: its start-up (building its node) is behind it
    started: bool = False


class Hub:
    """Runs tasks one at a time until every one has ended or none can go on.

    :meth:`run` returns to its caller (the driver) when no task can go on: each has ended, or
    waits for something no task will put.  A task may also hand control to the driver and get an
    answer back (:meth:`ask`), which is how a run is driven tick by tick.
    """

    def __init__(self) -> None:
        self.ready: deque[Task] = deque()
        self.tasks: list[Task] = []
        self._deadlines: list[list] = []  # heap of [deadline, seq, task, live]
        self._seq = itertools.count()
        self._idle: list[Task] = []  # tasks waiting for "nothing else can go on"
        self._told: set[Task] = set()  # idle tasks woken because nothing else could go on
        #: the task running now (None: the hub itself or the driver)
        self.current: Task | None = None
        #: when the running task was switched to (time.monotonic()), for the watchdog
        self.since = time.monotonic()
        #: whether the last time nothing could run was also with no deadline left (idle tasks told)
        self.stalled = False
        self.switches = 0
        #: task name -> seconds it ran (wall time between being switched to and giving control back)
        self.spent: dict[str, float] = {}
        self._loop = greenlet.greenlet(self._main)
        self._driver: Any = None
        #: the driver's answers to tasks made runnable together (:meth:`answer_all`)
        self._answers: dict[Task, Any] = {}
        #: called between switches (the engine's checks: a signal, a task that ended)
        self.between: Callable[[], None] = lambda: None
        #: called with each task that ends (returns or raises)
        self.on_end: Callable[[Task], None] = lambda task: None

    # ------------------------------------------------------------------ tasks
    def spawn(self, name: str, fn: Callable[[], Any]) -> Task:
        """A new task running ``fn()``, runnable now (after those already runnable)."""
        task = Task(name, fn)
        task.glet = greenlet.greenlet(lambda: self._body(task), parent=self._loop)
        self.tasks.append(task)
        self._wake(task)
        return task

    def _body(self, task: Task) -> None:
        try:
            task.code = task.run()
        except BaseException as exc:  # noqa: BLE001 - a node's failure is the engine's to judge
            task.error = exc
        task.done = True

    def alive(self) -> list[Task]:
        """The tasks that have not ended."""
        return [t for t in self.tasks if not t.done]

    # ------------------------------------------------------------------ waiting
    def _wake(self, task: Task) -> None:
        if not task.woken and not task.done:
            task.woken = True
            if task.entry is not None:
                task.entry[3] = False  # its deadline no longer counts
                task.entry = None
            self.ready.append(task)

    def wake(self, task: Task | None) -> None:
        """Make ``task`` runnable (it was waiting for something that came)."""
        if task is not None:
            self._wake(task)

    def block(self, deadline: float | None = None) -> bool:
        """Suspend the running task until woken, or until ``deadline`` (time.monotonic()).

        Returns True when woken, False when the deadline came first.
        """
        task = self.current
        if task is None:
            raise RuntimeError("block() outside a task")
        task.woken = False
        if deadline is not None:
            task.entry = [deadline, next(self._seq), task, True]
            heapq.heappush(self._deadlines, task.entry)
        self._loop.switch()
        return task.woken

    def idle(self) -> None:
        """Suspend the running task until it is woken or nothing else can go on."""
        task = self.current
        assert task is not None
        self._idle.append(task)
        self.block()

    def ask(self, question: Any) -> Any:
        """Hand ``question`` to the driver and suspend the running task until the driver answers."""
        task = self.current
        if task is None or self._driver is None:
            raise RuntimeError("ask() outside a task of a driven hub")
        self.current = None
        answer = self._driver.switch(("asked", task, question))
        if task in self._answers:  # answered with others at once (:meth:`answer_all`), run by the loop
            answer = self._answers.pop(task)
        self.current, self.since = task, time.monotonic()
        return answer

    # ------------------------------------------------------------------ running
    def run(self) -> tuple[str, Any, Any]:
        """Run tasks until none can go on (``("idle", None, None)``) or one asks the driver something.

        ``("asked", task, question)``: answer with :meth:`answer`.
        """
        self._driver = greenlet.getcurrent()
        return self._loop.switch()

    def answer_all(self, answers: dict[Task, Any]) -> tuple[str, Any, Any]:
        """Answer several waiting tasks at once: each runnable with its answer; then as :meth:`run`.

        None of them runs before all are answered (the tasks of one tick, which wait for each
        other), and they run in the order given.
        """
        for task, value in answers.items():
            self._answers[task] = value
            task.woken = False
            self._wake(task)
        return self.run()

    def answer(self, task: Task, value: Any) -> tuple[str, Any, Any]:
        """Resume ``task`` with the driver's answer to its question; then as :meth:`run`."""
        self._driver = greenlet.getcurrent()
        return task.glet.switch(value)

    def _main(self) -> None:
        while True:
            task = self._next()
            if task is None:
                self._driver.switch(("idle", None, None))
                continue
            self.current, self.since = task, time.monotonic()
            self.switches += 1
            task.glet.switch()
            self.current, task.started = None, True
            self.spent[task.name] = self.spent.get(task.name, 0.0) + time.monotonic() - self.since
            if task.done:
                self.on_end(task)
            self.between()

    def _next(self) -> Task | None:
        """The next task to run: a runnable one, else an idle one, else the first deadline's."""
        while True:
            if self.ready:
                task = self.ready.popleft()
                if task not in self._told:
                    self.stalled, self._told = False, set()  # something else runs: not stalled
                return task
            self.between()  # the engine may put something (a stop) when nothing else runs
            if self.ready:
                continue
            while self._deadlines and not self._deadlines[0][3]:
                heapq.heappop(self._deadlines)
            if self._idle and not self._deadlines:
                self.stalled = True  # told: nothing else can go on
                idle, self._idle = self._idle, []
                self._told = set(idle)
                for t in idle:
                    self._wake(t)
                continue
            if not self._deadlines:
                return None
            deadline, _, task, _ = heapq.heappop(self._deadlines)
            task.entry = None
            left = deadline - time.monotonic()
            if left > 0:
                time.sleep(left)  # nothing can happen before it: as on Zenoh, the wait times out
            task.woken = False
            return task


class _Subscription:
    """Samples of one key expression (or several, for an inbox), in the order they were put."""

    def __init__(self, hub: Hub) -> None:
        self.hub = hub
        self.samples: deque[Sample] = deque()
        self.waiter: Task | None = None

    def deliver(self, sample: Sample) -> None:
        self.samples.append(sample)
        if self.waiter is not None:
            waiter, self.waiter = self.waiter, None
            self.hub.wake(waiter)

    def try_recv(self) -> Sample | None:
        return self.samples.popleft() if self.samples else None

    def recv(self) -> Sample:
        while not self.samples:
            self.waiter = self.hub.current
            self.hub.block()
        return self.samples.popleft()

    def get(self, timeout: float | None = None) -> Sample | None:
        if self.samples:
            return self.samples.popleft()
        deadline = None if timeout is None else time.monotonic() + max(timeout, 0.0)
        while not self.samples:
            self.waiter = self.hub.current
            if not self.hub.block(deadline):
                self.waiter = None
                return None
        return self.samples.popleft()

    def try_get(self) -> Sample | None:
        return self.try_recv()


class _Inbox(_Subscription, Inbox):
    """An :class:`~platoon.io.transport.Inbox` of the in-process bus."""


@dataclass
class LocalRouter:
    """The in-process bus of one run: every put delivered at once to every matching subscription.

    Attributes
    ----------
    log : callable, optional
        Called with every put (key, payload, putter's name), after it is delivered.
    """

    hub: Hub
    graph: RunGraph
    log: Callable[[str, bytes, str], None] | None = None
    alive: set[str] = field(default_factory=set)
    _subs: list[tuple[str, _Subscription]] = field(default_factory=list)
    _routes: dict[str, list[_Subscription]] = field(default_factory=dict)
    _served: dict[str, bytes] = field(default_factory=dict)
    _watchers: list[Task] = field(default_factory=list)

    def put(self, key: str, payload: bytes, by: str) -> None:
        """Deliver ``payload`` to every subscription matching ``key``."""
        subs = self._routes.get(key)
        if subs is None:
            subs = self._routes[key] = [s for expr, s in self._subs if key_matches(expr, key)]
        sample = (key, payload)
        for s in subs:
            s.deliver(sample)
        if self.log is not None:
            self.log(key, payload, by)

    def add(self, expr: str, sub: _Subscription) -> None:
        """Subscribe ``sub`` to ``expr``."""
        self._subs.append((expr, sub))
        self._routes.clear()

    def drop(self, sub: _Subscription) -> None:
        """Unsubscribe ``sub`` from everything."""
        self._subs = [(e, s) for e, s in self._subs if s is not sub]
        self._routes.clear()

    def bus(self, name: str) -> LocalBus:
        """The bus of the node called ``name`` (one of the graph's, or ``launcher``)."""
        return LocalBus(self, name)

    def declare(self, name: str) -> None:
        """``name`` holds its liveliness token: whoever waits for it is woken."""
        self.alive.add(name)
        watchers, self._watchers = self._watchers, []
        for w in watchers:
            self.hub.wake(w)

    def undeclare(self, name: str) -> None:
        """``name`` no longer holds its token (its node ended)."""
        self.alive.discard(name)


class LocalBus:
    """A :class:`~platoon.io.transport.Bus` of one node on a :class:`LocalRouter`.

    Puts, subscriptions and served keys are checked against the node's declaration
    (:class:`UndeclaredKey`); ``launcher`` may put what the graph's launcher puts.
    """

    def __init__(self, router: LocalRouter, name: str) -> None:
        self.router, self.name = router, name
        self.spec: NodeSpec | None = None if name == "launcher" else router.graph.node(name)
        self._subs: list[_Subscription] = []
        self.closed = False
        #: what this node is (a ``node`` message), put once on ``node/<name>`` before its first put
        self.announce: bytes | None = None
        self._allowed: set[str] = set()  # the keys of its puts so far, all declared

    def _may_put(self, key: str) -> bool:
        if key in self._allowed:
            return True
        declared = self.router.graph.launcher if self.spec is None else self.spec.puts
        ok = any(key_matches(p, key) for p in declared)
        if ok:
            self._allowed.add(key)
        return ok

    def declare_publisher(self, key: str) -> None:
        """See :meth:`platoon.io.transport.Bus.declare_publisher` (checked against the graph)."""
        if not self._may_put(key):
            raise UndeclaredKey(f"{self.name} declares a publisher on {key}, not one of its keys")

    def put(self, key: str, payload: bytes) -> None:
        """Publish ``payload`` on ``key`` (checked against the graph)."""
        if not self._may_put(key):
            raise UndeclaredKey(f"{self.name} put on {key}, not one of its keys")
        if self.announce is not None:
            note, self.announce = self.announce, None
            self.router.put(self.router.graph.keys.node(self.name), note, self.name)
        self.router.put(key, payload, self.name)

    @property
    def subscriptions(self) -> list[_Subscription]:
        """The node's subscriptions (and inboxes), in the order it made them."""
        return list(self._subs)

    def _sub(self, sub: _Subscription, keys: tuple[str, ...]) -> None:
        for key in keys:
            if self.spec is not None and not self.spec.may_take(key):
                raise UndeclaredKey(f"{self.name} subscribes to {key}, not one of its inputs")
            self.router.add(key, sub)
        self._subs.append(sub)

    def subscribe(self, key: str, size: int = 1 << 16) -> _Subscription:
        """See :meth:`platoon.io.transport.Bus.subscribe` (checked against the graph)."""
        sub = _Subscription(self.router.hub)
        self._sub(sub, (key,))
        return sub

    def inbox(self, *keys: str) -> _Inbox:
        """See :meth:`platoon.io.transport.Bus.inbox` (checked against the graph)."""
        box = _Inbox(self.router.hub)
        self._sub(box, keys)
        return box

    def serve_latest(self, key: str) -> Callable[[bytes], None]:
        """See :meth:`platoon.io.transport.Bus.serve_latest` (checked against the graph)."""
        if self.spec is not None and key not in self.spec.serves:
            raise UndeclaredKey(f"{self.name} serves {key}, not one of its keys")

        def put(payload: bytes) -> None:
            self.router._served[key] = payload
            self.put(key, payload)

        return put

    def fetch(self, key: str, timeout: float = 2.0) -> bytes | None:
        """The newest payload served on ``key``, if any."""
        return self.router._served.get(key)

    def ready(self) -> None:
        """Declare this node's liveliness."""
        self.router.declare(self.name)

    def wait_alive(
        self, names: list[str], timeout: float, until: Callable[[], bool] | None = None
    ) -> list[str]:
        """Wait until every named node is ready, ``until()`` is true, or ``timeout`` [s] passed.

        Woken by each node that declares itself and by anything put to this node's subscriptions
        (a stop request while the others come up).
        """
        router, hub = self.router, self.router.hub
        deadline = time.monotonic() + timeout
        while True:
            missing = sorted(set(names) - router.alive)
            if not missing or (until is not None and until()):
                return missing
            task = hub.current
            router._watchers.append(task)  # type: ignore[arg-type]
            for sub in self._subs:
                sub.waiter = task
            if not hub.block(deadline):
                return sorted(set(names) - router.alive)

    def close(self) -> None:
        """Unsubscribe everything and give up the liveliness token."""
        if not self.closed:
            self.closed = True
            for sub in self._subs:
                self.router.drop(sub)
            self.router.undeclare(self.name)

    def __enter__(self) -> LocalBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
