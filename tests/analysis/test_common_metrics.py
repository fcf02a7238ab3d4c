"""The common yardstick (issue 36, item 1): every follower judged alike, whatever its controller declares.

The oracle: the same run twice, once by the hybrid MPC and once by the same MPC declaring a
d_des 0.1 m longer than it drives to.  The robots move alike (byte for byte the same commands),
so every common figure is the same while the ones against the controller's own d_des are not;
and with a constant spacing the MPC's own d_des is the yardstick, so for it both agree.  The gap
spread and the command steps are recomputed here from the raw messages, in plain Python.
"""

from __future__ import annotations

import math
import statistics
import textwrap
from pathlib import Path

import pytest

from agents.local import LocalEngine
from platoon.analysis.metrics import COMMON_METRICS, FOLLOWER_METRICS, summary
from platoon.config import load_config

LONGER = textwrap.dedent(
    """
    import dataclasses
    from platoon.control.controller import HybridMPCPolicy


    class Longer(HybridMPCPolicy):
        def decide(self, obs):
            d = super().decide(obs)
            return dataclasses.replace(d, d_des=d.d_des + 0.1)
    """
)


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    where = tmp_path_factory.mktemp("plugin")
    (where / "longer_ctrl.py").write_text(LONGER)
    import sys

    sys.path.insert(0, str(where))
    try:
        over = ["platoon.followers=2", "sim.duration=6.0", "sim.seed=1"]
        out = {}
        for kind in ("hybrid_mpc", "longer_ctrl:Longer"):
            cfg = load_config(None, [*over, f'controller.kind="{kind}"'])
            res = LocalEngine(cfg, record=False).run()
            assert res.ok, (res.done, res.failed)
            out[kind] = (res.kept, summary(res.kept))
        return out
    finally:
        sys.path.remove(str(where))


def test_the_common_figures_do_not_depend_on_the_declared_d_des(two_runs):
    (rec_a, a), (rec_b, b) = two_runs["hybrid_mpc"], two_runs["longer_ctrl:Longer"]
    assert rec_a.topic("cmd/f2") == rec_b.topic("cmd/f2")  # the same driving
    for n in ("f1", "f2"):
        for k in COMMON_METRICS:
            assert a["followers"][n][k] == b["followers"][n][k], (n, k)
        # Against its own declaration, the longer one seems 0.1 m off (RMS(e - 0.1) >= 0.1 - RMS(e)).
        for k in ("spacing_error_rms_m", "rms_tracking_error_m"):
            assert b["followers"][n][k] >= 0.1 - a["followers"][n][k] - 1e-9, (n, k)
        # The MPC's own d_des with a constant spacing is the run's policy: both measures agree.
        m = a["followers"][n]
        assert m["common_spacing_error_rms_m"] == pytest.approx(m["spacing_error_rms_m"], abs=1e-12)
        assert m["common_tracking_error_rms_m"] == pytest.approx(m["rms_tracking_error_m"], abs=1e-12)
        assert m["common_path_rms_m"] == a["ground_truth"]["path_rms_m"][n]
    assert set(COMMON_METRICS) <= set(FOLLOWER_METRICS)


def test_the_gap_spread_and_the_command_steps_as_plain_python_computes_them(two_runs):
    rec, s = two_runs["hybrid_mpc"]
    Ts = rec.config["mpc"]["Ts"]
    poses = {n: {round(p["t"], 6): p for p in rec.topic(f"world/{n}/pose")} for n in ("leader", "f1")}
    gaps = [
        math.hypot(p["x"] - poses["leader"][t]["x"], p["y"] - poses["leader"][t]["y"])
        for t, p in poses["f1"].items()
        if t >= 2.0 - 1e-9 and t in poses["leader"]
    ]
    m = s["followers"]["f1"]
    assert m["common_gap_std_m"] == pytest.approx(statistics.pstdev(gaps), rel=1e-9)
    cmds = sorted(rec.topic("cmd/f1"), key=lambda c: c["tick"])
    steps = [b[w] - a[w] for a, b in zip(cmds, cmds[1:]) for w in ("omega_l", "omega_r")]
    assert m["common_domega_max"] == pytest.approx(max(abs(d) for d in steps), rel=1e-12)
    assert m["common_domega_rms"] == pytest.approx(
        math.sqrt(sum(d * d for d in steps) / len(steps)), rel=1e-9
    )
    assert m["common_wheel_accel_rms"] == pytest.approx(m["common_domega_rms"] / Ts, rel=1e-9)


def test_a_time_gap_policy_measures_against_the_true_speed():
    over = ["platoon.followers=1", "sim.duration=5.0", 'platoon.spacing="time_gap"', "platoon.headway=0.5"]
    cfg = load_config(None, over)
    res = LocalEngine(cfg, record=False).run()
    s = summary(res.kept)
    base, headway = s["yardstick"]["f1"]["base_m"], s["yardstick"]["f1"]["headway_s"]
    assert headway == 0.5 and base == pytest.approx(cfg.mpc.d_safe + cfg.margin() + cfg.mpc.eps)
    m = s["followers"]["f1"]
    # The MPC's d_des takes its last command's speed, the yardstick the true one: close, not equal.
    assert m["common_spacing_error_rms_m"] != m["spacing_error_rms_m"]
    assert m["common_spacing_error_rms_m"] == pytest.approx(m["spacing_error_rms_m"], abs=0.02)


@pytest.mark.parametrize(
    "odd",
    [None, b'{"t":0.33,"x":NaN,"y":0.0,"theta":0.0}', b'{"t":0.33,"x":1,"y":true,"theta":0.0}', b"[1]"],
)
def test_a_track_read_straight_from_its_payloads_is_the_one_read_from_its_messages(odd):
    # Track.of_topic reads plain poses without a dict each; anything else goes the dicts' way.
    import numpy as np

    from platoon.analysis.metrics import Track
    from platoon.io.recording import Recording

    def recording() -> Recording:
        rec = Recording(Path("t.mcap"))
        payloads = [
            b'{"t":0.22,"x":2,"y":0.5,"theta":0.1,"robot":"f1"}',
            b'{"t":0.11,"x":1.5,"y":0.25,"theta":0.0}',
        ]
        payloads += [b'{"t":0.22,"x":2.5,"y":0.5,"theta":0.1}'] + ([odd] if odd is not None else [])
        for i, p in enumerate(payloads):
            rec.messages.add("platoon/r/world/f1/pose", i, p)
        return rec

    mine, theirs = Track.of_topic(recording(), "world/f1/pose"), Track.of(recording().topic("world/f1/pose"))
    assert np.array_equal(mine.t, theirs.t) and np.array_equal(mine.pose, theirs.pose, equal_nan=True)
    assert list(mine.t[:2]) == [0.11, 0.22] and mine.pose[1, 0] == 2.5  # the later of equal times
    assert Track.of_topic(recording(), "world/f2/pose").t.size == 0
