"""The fault matrix: every node kind x every way to fail x every on_failure x both clocks.

Each cell is a real run (``--foxglove`` on) into which one fault is injected at a tick drawn from
the seed (the ``faults`` fixture of tests/conftest.py).  Each must end, or go on, as the README's fault table
says: its exit code and last line name the node; no process of the run is left; the credentials
are gone; the recording is finished, or read as truncated with everything up to the fault; and
no robot gets closer than d_safe to the robot ahead of it after the fault.

``make test`` runs three cells drawn from a seed; ``make test-faults`` runs them all
(``PLATOON_FAULT_MATRIX=all``).
"""

from __future__ import annotations

import itertools
import math
import os
import random
import signal
from dataclasses import dataclass

import pytest

from platoon.commands.cli import outcome
from platoon.config import load_config
from platoon.io.graph import run_graph
from platoon.io.messages import Keys
from platoon.io.recording import read_recording
from platoon.problem.chain import robot_names
from platoon.runtime.launcher import launch

pytestmark = pytest.mark.slow

KINDS = ("world", "camera", "leader", "recorder", "viewer", "controller", "group")
WAYS = {"kill": signal.SIGKILL, "exit1": signal.SIGUSR1, "exit0": signal.SIGUSR2, "hang": signal.SIGSTOP}
POLICIES = ("stop", "brake", "restart")
CLOCKS = ("lockstep", "realtime")

CELLS = list(itertools.product(KINDS, WAYS, POLICIES, CLOCKS))
#: The radio's cells (issue 27): run with platoon.topology = "predecessor", so that it exists.
RADIO_CELLS = list(itertools.product(("radio",), WAYS, POLICIES, CLOCKS))
#: A radio with a range (it reads ground truth), restarted (issue 35, item 3: it deadlocked).
RADIO_CELLS += list(itertools.product(("ranged_radio",), WAYS, ("restart",), CLOCKS))
#: The ROS 2 bridge (issue 38): run with run.ros2 = 0, so that it exists.
ROS2_CELLS = list(itertools.product(("ros2",), WAYS, POLICIES, CLOCKS))
#: controller-f2 of configs/maneuvers.toml, 16 s (issue 35): a fault while the chain changes.
MANEUVER_CELLS = list(itertools.product(("maneuver",), WAYS, POLICIES, ("lockstep",)))
#: The cells ``make test`` runs are drawn afresh each run (tests/conftest.py sets the seed for
#: every xdist worker alike and prints it; PLATOON_FAULT_SEED=N repeats a draw).
SEED = int(os.environ.get("PLATOON_FAULT_SEED", "22"))
_draw = random.Random(SEED)
CHOSEN = (
    CELLS + RADIO_CELLS + MANEUVER_CELLS + ROS2_CELLS
    if os.environ.get("PLATOON_FAULT_MATRIX") == "all"
    else _draw.sample(CELLS, 3)
    + _draw.sample(RADIO_CELLS, 1)
    + _draw.sample(MANEUVER_CELLS, 1)
    + _draw.sample(ROS2_CELLS, 1)
)


@dataclass(frozen=True)
class Expected:
    """What a cell must do: its exit code, the nodes its last line names, restarts, its end."""

    code: int
    names: tuple[str, ...]
    restarted: bool = False
    to_the_end: bool = False  # the run reaches its end (brake, or restarts that succeeded)


def expected(kind: str, way: str, policy: str, clock: str) -> Expected:
    """The README's fault table, as code."""
    names = {"group": ("controller-f1", "controller-f2")}.get(kind, (_node(kind),))
    if kind in ("viewer", "ros2") and way == "hang" and clock == "lockstep":
        # Nothing waits for the viewer (or the bridge, once the run began): a lockstep run ends
        # before its hang is seen, and the stopped node is ended with the run ("did not end with the run").
        return Expected(1, names)
    if not _spare(kind) or policy == "stop":
        return Expected(1, names)
    if policy == "brake":
        return Expected(1, names, to_the_end=True)
    return Expected(0, (), restarted=True, to_the_end=True)


def _spare(kind: str) -> bool:
    """Whether the run's node graph says the run can restart, or go on without, that node."""
    over = ["platoon.topology=predecessor", "run.ros2=0"] + (
        [] if kind == "maneuver" else ["platoon.followers=2"]
    )
    cfg = load_config("maneuvers" if kind == "maneuver" else None, over)
    return run_graph(cfg, Keys("fm")).node(_node(kind)).spare


def _node(kind: str) -> str:
    names = {"controller": "controller-f1", "group": "controller-f1", "ranged_radio": "radio"}
    return {**names, "maneuver": "controller-f2"}.get(kind, kind)


def _overrides(kind: str, policy: str, clock: str) -> tuple[str | None, list[str]]:
    """The cell's config (None: paper.toml) and overrides."""
    over = [
        f'run.clock="{clock}"',
        f'run.on_failure="{policy}"',
        "run.stall_timeout=2.0",
        "run.restart_backoff=0.2",
    ]
    if kind == "maneuver":
        return "maneuvers", [*over, "sim.duration=16.0"]
    over += [
        "platoon.followers=2",
        f"run.controllers_per_process={2 if kind == 'group' else 1}",
        "sim.duration=6.0",
    ]
    over += ["platoon.topology=predecessor"] if kind in ("radio", "ranged_radio") else []
    over += ["run.ros2=0"] if kind == "ros2" else []
    return None, over + (["radio.range=5.0"] if kind == "ranged_radio" else [])


@pytest.mark.parametrize("cell", CHOSEN, ids=lambda c: "-".join(c))
def test_a_fault_ends_the_run_or_not_as_documented(tmp_path, faults, command_lines, cell):
    kind, way, policy, clock = cell
    rng = random.Random(f"{SEED}-{'-'.join(cell)}")
    base, over = _overrides(kind, policy, clock)
    cfg = load_config(base, over)
    # (maneuvers: around f3's leave at 8 s, f6's join at 14 s, or between)
    tick = rng.randint(60, 130) if kind == "maneuver" else rng.randint(8, 20)
    fault = faults.At(_node(kind), WAYS[way], tick, cfg.mpc.Ts)
    run_id = f"fm-{'-'.join(cell)}"
    res = launch(
        cfg,
        base,
        over,
        record=tmp_path / "m.mcap",
        run_id=run_id,
        foxglove="127.0.0.1:0",
        on_spawn=fault.spawn,
        on_tick=fault.tick,
    )
    assert fault.sent is not None, "the fault was never sent"
    want = expected(kind, way, policy, clock)
    code, line = outcome(cfg, res)
    print(f"FIGURE cell {run_id}: exit {code}, {line or 'ok'}")
    print(f"FIGURE cell {run_id}: restarted {res.restarted}, {res.wall_time:.1f} s wall")
    assert code == want.code, (line, res.done, res.returncodes)
    for name in want.names:
        assert name in line, line
    if want.restarted and not res.restarted:
        # Nothing waits for a viewer (or the bridge): a lockstep run may end before its restart is due.
        assert kind in ("viewer", "ros2") and clock == "lockstep" and res.pending == [kind], res
    elif want.restarted:
        # Only the failed node: no innocent one blamed (a restarted ranged radio once stalled
        # the run until the stall check restarted both controllers).
        # (a controller's process may run others: they restart with it, as one group)
        unit = next(
            u
            for u in run_graph(cfg, Keys(run_id)).units(cfg.run.controllers_per_process)
            if _node(kind) in u.names
        )
        assert set(res.restarted) == set(unit.names), res.restarted
    if want.to_the_end:
        assert res.done is not None and res.done["reason"] == "duration", res.done
    assert not command_lines(run_id)
    assert not (tmp_path / "m.auth").exists()
    rec = read_recording(tmp_path / "m.mcap")
    if kind == "recorder":  # it has what it had written when it failed (it lags the run)
        assert rec.topic("cmd/leader")
    else:  # everything up to the fault is there
        assert max(c["tick"] for c in rec.topic("cmd/leader")) >= tick - 1
    gap = closest_after(rec, cfg, fault.sent_t)
    print(f"FIGURE cell {run_id}: closest gap after the fault {gap:.4f} m")
    assert gap >= cfg.mpc.d_safe, gap


def closest_after(rec, cfg, t0: float) -> float:
    """The smallest ground-truth distance of a robot to the one ahead of it in the chain in
    force (maneuvers: the schedule's) from ``t0`` on [m]."""
    names = robot_names(cfg.platoon.followers)
    truth = {n: {round(p["t"], 9): p for p in rec.topic(f"world/{n}/pose")} for n in names}
    schedule = cfg.schedule() if cfg.events else None
    gaps = []
    for t, poses in _instants(truth, names, t0):
        chain = schedule.chain(math.floor(t / cfg.mpc.Ts + 1e-9)) if schedule is not None else names
        gaps += [math.dist(poses[a], poses[b]) for a, b in zip(chain, chain[1:])]
    return min(gaps, default=math.inf)


def _instants(truth, names, t0):
    """(t, robot -> (x, y)) at every instant from ``t0`` on that has every robot's pose."""
    for t in sorted(truth[names[0]]):
        if t >= t0 and all(t in truth[n] for n in names):
            yield t, {n: (truth[n][t]["x"], truth[n][t]["y"]) for n in names}
