"""Configs one step off the shipped ones, drawn by hypothesis (issue 35): each is refused at load in
one line, or runs to its end on the one-process engine with exit 0, finite ground truth, and a
recording that replays exactly.

``make test`` draws the same 30 each run; ``make test-fuzz`` 500 afresh (``PLATOON_FUZZ``); a failing draw
prints the ``--set`` lines that reproduce it (``platoon run --engine local --set ...``).  The
share of draws refused per reason is printed as ``FIGURE`` lines.
"""

from __future__ import annotations

import collections
import math
import os
import re

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agents.local import LocalEngine
from platoon.analysis.replay import replay
from platoon.config import ConfigError, load_config
from platoon.control.registry import check_plugins
from platoon.io.graph import check_sizes
from platoon.problem.leader import PROFILES
from platoon.problem.radio import TOPOLOGIES

pytestmark = pytest.mark.slow

DRAWS = int(os.environ.get("PLATOON_FUZZ", "30"))
#: make test's 30 draws are the same each run (a landing must not hang on a new draw);
#: make test-fuzz draws afresh
FIXED = "PLATOON_FUZZ" not in os.environ
REFUSED: collections.Counter[str] = collections.Counter()
RAN: list[float] = []


def _toml(v) -> str:
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, dict):
        return "{" + ",".join(f"{k}={_toml(x)}" for k, x in v.items()) + "}"
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(_toml(x) for x in v) + "]"
    return repr(v)


@st.composite
def overrides(draw) -> list[str]:
    """``--set`` lines of a config drawn from the documented keys."""
    k = draw(st.integers(1, 8))
    over = [f"platoon.followers={k}", f"sim.duration={draw(st.sampled_from([3.0, 5.0, 8.0]))}"]
    over.append(f"sim.seed={draw(st.integers(0, 2**16))}")
    profile = draw(st.sampled_from([*PROFILES, "waypoints"]))
    over.append(f'leader.profile="{profile}"')
    if profile == "waypoints":
        # Waypoints are world coordinates the layout never moves (issue 36): a user starts the
        # leader where the chain fits behind it (the field grows to the right if need be).
        x0, y0 = 0.15 + 0.2 * k + draw(st.floats(0.0, 0.4)), draw(st.floats(0.3, 0.9))
        pts = [[0.0, x0, y0], [4.0, x0 + draw(st.floats(-0.3, 0.3)), y0 + draw(st.floats(-0.2, 0.2))]]
        over += [f"leader.x={x0}", f"leader.y={y0}", "leader.theta=0.0", f"leader.waypoints={_toml(pts)}"]
    topology = draw(st.sampled_from(TOPOLOGIES))
    over.append(f'platoon.topology="{topology}"')
    if draw(st.booleans()):
        over += [f"radio.loss={draw(st.sampled_from([0.0, 0.1, 0.5]))}",
                 f"radio.latency={draw(st.sampled_from([0.0, 0.05, 0.2]))}",
                 f"radio.burst={draw(st.sampled_from([0.0, 0.05]))}",
                 f"radio.range={draw(st.sampled_from([0.0, 0.3, 2.0]))}"]  # fmt: skip
    for _ in range(draw(st.integers(0, 2))):
        r = draw(st.integers(1, k))
        over.append(f"robots.f{r}.robot.omega_max={draw(st.sampled_from([3.0, 4.0, 6.283185307179586]))}")
    if draw(st.integers(0, 3)) == 0:
        if profile != "waypoints" and draw(st.booleans()):
            # Obstacles fix the layout (issue 36): a leader placed where the chain fits behind it,
            # or the chain asked to shift in all the same.
            x = 0.15 + 0.2 * k * math.cos(0.4) + draw(st.floats(0.0, 0.3))
            over += [f"leader.x={x}", f"leader.y={0.12 + 0.2 * k * math.sin(0.4)}", "leader.theta=0.4"]
        elif profile != "waypoints":
            over.append('platoon.fit="shift"')
        obs = {
            "x": draw(st.floats(0.1, 1.5)),
            "y": draw(st.floats(0.05, 1.15)),
            "radius": draw(st.floats(0.02, 0.08)),
        }
        over.append(f"world.obstacles=[{_toml(obs)}]")
    events = []
    for _ in range(draw(st.integers(0, 3)) if k >= 2 else 0):
        robot = f"f{draw(st.integers(1, k))}"
        at = draw(st.sampled_from([0.5, 1.0, 2.0, 3.5]))
        if draw(st.booleans()):
            events.append(
                {"kind": "leave", "robot": robot, "at": at, "x": draw(st.floats(0.1, 1.5)), "y": 1.1}
            )
        else:
            e = {"kind": "join", "robot": robot, "at": at}
            if draw(st.booleans()):
                e.update(after=f"f{draw(st.integers(1, k))}", open=draw(st.sampled_from([0.5, 1.0, 2.0])))
            events.append(e)
    if events:
        over += ['mpc.avoid="all"', f"events={_toml(events)}"]
    return over


def _reason(message: str) -> str:
    """A refusal's reason, without its figures and names (for the shares)."""
    text = message.split(": ", 1)[-1]
    return re.sub(r"-?\d+(\.\d+)?(e-?\d+)?|'[^']*'|\bf\d+\b|\([^)]*\)", "#", text)[:70]


def check(over: list[str]) -> None:
    """One draw: refused in one line (its reason counted), or run, finite, and replayed exactly."""
    again = "platoon run --engine local " + " ".join(f"--set '{o}'" for o in over)
    try:  # what platoon run checks before it starts anything (exit 2, one line)
        cfg = load_config(None, over)
        check_sizes(cfg)
        check_plugins(cfg)
    except ConfigError as exc:
        assert "\n" not in str(exc), str(exc)
        REFUSED[_reason(str(exc))] += 1
        return
    res = LocalEngine(cfg, record=False, timeout=120.0).run()
    assert res.ok and res.done is not None and res.done["reason"] == "duration", (
        again, res.done, res.failed, res.errors,
    )  # fmt: skip
    rec = res.kept
    for n in ["leader", *(f"f{k}" for k in range(1, cfg.platoon.followers + 1))]:
        poses = rec.topic(f"world/{n}/pose")
        assert poses and all(math.isfinite(p["x"]) and math.isfinite(p["y"]) for p in poses), (again, n)
    rep = replay(rec)
    assert rep.matched, (again, rep.first)
    RAN.append(res.wall_time)


def test_drawn_configs_are_refused_in_one_line_or_run_and_replay_exactly():
    @settings(max_examples=DRAWS, deadline=None, database=None, print_blob=True, derandomize=FIXED,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])  # fmt: skip
    @given(overrides())
    def draw(over: list[str]) -> None:
        check(over)

    REFUSED.clear()
    RAN.clear()
    draw()
    total = sum(REFUSED.values()) + len(RAN)
    for why, n in REFUSED.most_common():
        print(f"FIGURE fuzz refused {n / total:.0%} ({n}/{total}): {why}")
    print(f"FIGURE fuzz ran {len(RAN) / total:.0%} ({len(RAN)}/{total}), slowest {max(RAN, default=0):.1f} s")
    assert RAN and all(n / total <= 0.25 for n in REFUSED.values()), REFUSED
