"""The node SDK: a node of your own, in a separate process, in a few lines.

Start a run that leaves a node to you (``platoon run --listen tcp/127.0.0.1:7447 --run-id demo
--external controller-f1``: it prints the node's credentials file), then::

    from platoon.runtime.sdk import connect

    with connect("controller-f1", run="demo", endpoint="tcp/127.0.0.1:7447", auth=AUTH) as node:
        p = node.config.mpc_params()
        for obs in node.observations("f1"):        # one per tick, until the run's last
            node.command(obs, 1.0, 1.0, d_des=p.d_safe + p.margin + p.eps)

:func:`connect` opens the node's Zenoh session with the run's credentials (and TLS folder for a
``tls/`` endpoint), fetches the run's config (checked against ``expect``, if given) and says
what the node is (``kind: "external"`` in the recording's ``nodes``).
:meth:`Node.observations` declares the node's subscriptions, then its liveliness (the world
waits for it before the first tick), and yields at each tick an
:class:`~platoon.control.protocol.Observation` with every frame the camera said it sent (the
same frames a platoon controller gets); it ends on the run's final tick.  A leader:
:meth:`Node.ticks` and :meth:`Node.lead`.  The rules (ticks in sequence, frames counted) are
the run's own nodes' (:mod:`platoon.io.wire`).
"""

from __future__ import annotations

import shlex
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from platoon.config import Config, config_differences, config_from_dict
from platoon.control.checks import problem
from platoon.control.protocol import Decision, Observation
from platoon.errors import ControllerError, UsageError
from platoon.io.auth import read_credential
from platoon.io.bus import ZenohBus
from platoon.io.follower import ChainFeed, Follower, RadioFeed
from platoon.io.messages import Keys, encode, parse
from platoon.io.tls import client_tls
from platoon.io.transport import Subscription
from platoon.io.wire import FrameFeed, config_answer, in_sequence, served_config
from platoon.shipped import platoon_version

__all__ = ["Node", "connect"]


class Node:
    """A node of a run, not one of platoon's own (see the module docstring).

    Parameters
    ----------
    name : str
        Its node name: ``controller-f1``, ``leader``, ... (what ``--external`` left out).
    run : str
        The run id.
    endpoint : str
        The run's router, ``tcp/HOST:PORT`` or ``tls/HOST:PORT``.
    auth : path, optional
        Its credentials file (or the run's auth folder), for a run with ``run.secure``.
    tls_dir : path, optional
        For a ``tls/`` endpoint: a folder with ``ca.pem``, ``cert.pem``, ``key.pem``.
    expect : Config, optional
        The config this node was written for: :class:`UsageError` naming the first keys where
        the run's differs (without it the node takes the run's as it is).
    """

    def __init__(
        self,
        name: str,
        run: str,
        endpoint: str,
        *,
        auth: str | Path | None = None,
        tls_dir: str | Path | None = None,
        expect: Config | None = None,
    ) -> None:
        self.name, self.keys = name, Keys(run)
        cred = read_credential(auth, name) if auth else None
        tls = None
        if endpoint.startswith("tls/"):
            if not tls_dir:
                raise UsageError("a tls/ endpoint needs tls_dir (ca.pem, cert.pem, key.pem)")
            tls = client_tls(str(tls_dir))
        self.bus = ZenohBus(endpoint, name, self.keys, auth=cred, tls=tls)
        robot = name.removeprefix("controller-")
        self.bus.announce = encode(
            {
                "node": name,
                "robot": robot,
                "kind": "external",
                "version": platoon_version(),
                "command": shlex.join(sys.argv),
            }
        )
        answer = config_answer(served_config(self.bus, self.keys.config))
        if answer is None:
            self.bus.close()
            raise UsageError(f"the run {run} serves no config (is it running, with this run id?)")
        if expect is not None:
            diff = config_differences(expect.to_dict(), answer["config"])
            if diff:
                self.bus.close()
                shown = "; ".join(f"{k}: node {a!r}, run {b!r}" for k, a, b in diff[:3])
                raise UsageError(f"config differs from the run's: {shown}")
        #: the run's config, as its launcher serves it
        self.config: Config = config_from_dict(answer["config"], f"the config of run {run}")
        self._followers: dict[str, Follower] = {}

    def __enter__(self) -> Node:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        """Leave the run: undeclare everything, close the session."""
        self.bus.close()

    def observations(self, robot: str, *, everyone: bool | None = None) -> Iterator[Observation]:
        """At each tick, what follower ``robot`` sees; ends on the run's final tick.

        Answer each with :meth:`command` before asking for the next: the world waits for it.
        ``everyone``: the frames of every robot of the run, not only its own and its
        predecessor's (default: as a platoon controller of this run has them: every robot's
        with ``mpc.avoid = "all"`` or maneuvers).  It is a platoon follower in every way but its
        controller (:class:`~platoon.io.follower.Follower`): it hears the radio and follows the
        chain in force as the run's own followers do.
        """
        follower = self._followers[robot] = Follower(self.config, robot, everyone=everyone)

        def unreadable() -> None:
            follower.dropped += 1

        buffers = {r: [b] for r, b in follower.frames.items()}
        feed = FrameFeed(self.bus.subscribe(self.keys.camera_poses), buffers, unreadable)
        ready = self.bus.subscribe(self.keys.camera_ready)
        lockstep = self.config.run.clock == "lockstep"
        radio = RadioFeed(self.bus, self.keys, [follower], lockstep, False) if follower.plans else None
        chains = ChainFeed(self.bus, self.keys, self.config, False) if self.config.events else None
        for key in (self.keys.cmd(robot), self.keys.diagnostics(robot)):
            self.bus.declare_publisher(key)
        if follower.sends_plan:
            self.bus.declare_publisher(self.keys.plan(robot))
        self.bus.ready()
        for msg in self._in_sequence(ready, "ready"):
            feed.take_until(msg)
            if radio is not None and not radio.take_until(msg["tick"]):
                return
            if chains is not None and not chains.take_until(msg["tick"]):
                return
            yield follower.observe(msg["t"], msg["tick"], chains.chain if chains is not None else None)

    def command(
        self,
        obs: Observation,
        omega_l: float,
        omega_r: float,
        *,
        d_des: float,
        diagnostics: dict | None = None,
        plan: Any = None,
    ) -> None:
        """Send follower ``obs.robot``'s wheel speeds [rad/s] for ``obs``'s tick, and its diagnostics.

        ``d_des`` [m] is the distance it aims for (what the report measures spacing against);
        ``plan`` its predicted positions (N, 2) or poses (N, 3) over a horizon, world frame: sent
        over the radio, before the command, when someone hears it (a follower that sends none
        is heard as having no plan).  What a launched controller's decision is checked for
        (:func:`platoon.control.checks.problem`: finite wheel speeds, ``d_des > 0``, a plan's
        shape) is checked here: a :class:`~platoon.errors.ControllerError` naming the robot and
        tick, and nothing sent.
        """
        follower = self._followers.get(obs.robot)
        if follower is None:  # commanding without observations(): a follower of its own
            follower = self._followers[obs.robot] = Follower(self.config, obs.robot)
        decision = Decision((omega_l, omega_r), d_des, diagnostics if diagnostics is not None else {}, plan)
        # The checks a launched controller's decisions get (nothing sent if one fails).
        wrong = problem(decision, self.config.for_robot(obs.robot).mpc.horizon)
        if wrong is not None:
            where = f"{obs.robot}'s command at tick {obs.tick} (t = {obs.t:g} s)"
            raise ControllerError(f"{where}: {wrong.replace('returned ', '', 1)}", obs.robot, obs.tick)
        diag = {"solve_ms": 0.0, **decision.diagnostics}
        sent, cmd, diag = follower.answer(obs, Decision(decision.omega, d_des, diag, plan))
        if sent is not None:
            self.bus.put(self.keys.plan(obs.robot), encode(sent))
        self.bus.put(self.keys.cmd(obs.robot), encode(cmd))
        self.bus.put(self.keys.diagnostics(obs.robot), encode(diag))

    def ticks(self) -> Iterator[tuple[int, float]]:
        """Each clock tick (number, sim time [s]) until the run's final one (a leader's input)."""
        clock = self.bus.subscribe(self.keys.clock)
        self.bus.declare_publisher(self.keys.cmd("leader"))
        self.bus.ready()
        for msg in self._in_sequence(clock, "clock"):
            yield msg["tick"], msg["t"]

    def _in_sequence(self, sub: Subscription, schema: str) -> Iterator[dict[str, Any]]:
        """The messages of ``sub`` that are the next tick, in turn, until the run's final one."""
        expected = 0
        while True:
            msg = parse(sub.recv()[1], schema)
            if msg is None or not in_sequence(msg, expected, self.config.mpc.Ts):
                continue
            expected = msg["tick"] + 1
            if msg.get("final"):
                return
            yield msg

    def lead(self, tick: int, t: float, omega_l: float, omega_r: float) -> None:
        """Send the leader's wheel speeds [rad/s] for tick ``tick`` at ``t`` [s]."""
        payload = {"t": t, "tick": tick, "omega_l": float(omega_l), "omega_r": float(omega_r)}
        self.bus.put(self.keys.cmd("leader"), encode(payload))


def connect(
    name: str,
    *,
    run: str,
    endpoint: str,
    auth: str | Path | None = None,
    tls_dir: str | Path | None = None,
    expect: Config | None = None,
) -> Node:
    """Join run ``run`` at ``endpoint`` as the node ``name`` (a context manager; see :class:`Node`)."""
    return Node(name, run, endpoint, auth=auth, tls_dir=tls_dir, expect=expect)
