"""The follower-controller protocol: the registry, the hybrid MPC through it, the pure-pursuit baseline."""

from __future__ import annotations

import math
import re
import sys
import textwrap

import numpy as np
import pytest

from platoon.config import ConfigError, load_config
from platoon.control.baseline import PurePursuit
from platoon.control.controller import HybridMPCPolicy, from_config
from platoon.control.observation import smooth_frames
from platoon.control.protocol import Decision, Observation
from platoon.control.registry import available, build, policy_rng, resolve


def _obs(t, tick, own, lead, sent=()):
    return Observation(t, tick, "f1", "leader", {"f1": tuple(own), "leader": tuple(lead)}, {}, tuple(sent))


def _frame(t, x, y, th=0.0):
    return {"t": t, "x": x, "y": y, "theta": th}


def test_the_shipped_kinds_resolve_and_a_wrong_kind_is_one_line():
    assert resolve("hybrid_mpc") is HybridMPCPolicy and resolve("pure_pursuit") is PurePursuit
    assert {"hybrid_mpc", "pure_pursuit"} <= set(available())
    for kind, says in [
        ("nosuch", "unknown kind 'nosuch'"),
        ("no_such_module_here:X", "cannot import no_such_module_here"),
        ("json:nothing", "json has no nothing"),
        ("json:loads", "is not a class"),
        ("json:JSONDecoder", "does not meet the controller protocol (no decide method)"),
    ]:
        with pytest.raises(ConfigError, match=re.escape(says)) as info:
            resolve(kind)
        assert "\n" not in str(info.value)


def test_a_class_on_the_path_and_an_entry_point_resolve(tmp_path, monkeypatch):
    (tmp_path / "userctl.py").write_text(
        textwrap.dedent(
            """
            from platoon.control.protocol import Decision

            class Still:
                def __init__(self, cfg, robot, rng):
                    self.draw = float(rng.random())

                def decide(self, obs):
                    return Decision((0.0, 0.0), 0.2, {"draw": self.draw})
            """
        )
    )
    dist = tmp_path / "userctl-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: userctl\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[platoon.controllers]\nstill = userctl:Still\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    cfg = load_config(None, ["controller.kind=userctl:Still"])
    ctrl = build(cfg, "f2")
    assert type(ctrl).__name__ == "Still"
    assert "still" in available() and "userctl" in available()["still"]
    assert resolve("still") is type(ctrl)
    # Seeded by the run's seed and the robot: the same draw each time, another for another robot.
    assert build(cfg, "f2").draw == ctrl.draw != build(cfg, "f3").draw
    assert policy_rng(cfg, "f2").random() == policy_rng(cfg, "f2").random()
    sys.modules.pop("userctl", None)


def test_the_hybrid_mpc_through_the_protocol_decides_as_the_follower_controller():
    """The oracle: FollowerController.step on the same frames, as the node called it before."""
    cfg = load_config(None, [])
    policy, ctrl = HybridMPCPolicy(cfg, "f1"), from_config(cfg)
    rng = np.random.default_rng(3)
    own, lead = [], []
    prev = (0.0, 0.0)
    for tick in range(40):
        t = round(tick * cfg.mpc.Ts, 9)
        if tick % 7 != 3:  # now and then no new frame
            own = [_frame(t - 0.05, 0.3 + 0.004 * tick, 0.3 + rng.normal(0, 1e-3), 0.4)]
            lead = (lead + [_frame(t - 0.05, 0.5 + 0.009 * tick, 0.38, 0.4)])[-16:]
        if tick < 2:
            own, lead = [], []
        dec = policy.decide(_obs(t, tick, own, lead))
        if not own:
            expected = ctrl.brake(t)
        else:
            xy, _ = smooth_frames(lead, cfg.mpc.lead_window)
            o = own[-1]
            expected = ctrl.step(
                np.array([o["x"], o["y"], o["theta"]]), xy, now=t, own_t=o["t"], lead_t=lead[-1]["t"]
            ).omega
        assert dec.omega == (float(expected[0]), float(expected[1]))
        assert dec.d_des == cfg.mpc_params().desired_distance(prev)  # of the command before
        prev = dec.omega


def test_stale_frames_brake_both_controllers():
    cfg = load_config(None, [])
    for cls in (HybridMPCPolicy, PurePursuit):
        ctrl = cls(cfg, "f1", policy_rng(cfg, "f1"))
        old = cfg.mpc.max_age + 0.01
        dec = ctrl.decide(_obs(1.0, 9, [_frame(1.0 - old, 0.2, 0.3)], [_frame(1.0, 0.45, 0.3)]))
        assert dec.omega == (0.0, 0.0) and dec.diagnostics["status"] == "stale"
        assert ctrl.decide(_obs(1.1, 10, [], [])).diagnostics["status"] == "no_observation"


def test_pure_pursuit_steers_towards_its_predecessor_and_keeps_its_limits():
    cfg = load_config(None, ["controller.kind=pure_pursuit"])
    p = cfg.mpc_params()
    pp = build(cfg, "f1")
    left = pp.decide(_obs(0.0, 0, [_frame(0.0, 0.0, 0.0)], [_frame(0.0, 0.4, 0.1)]))
    assert left.omega[1] > left.omega[0] > 0  # forward, turning left
    far = pp.decide(_obs(0.11, 1, [_frame(0.11, 0.0, 0.0)], [_frame(0.11, 3.0, -0.5)]))
    assert max(abs(w) for w in far.omega) == pytest.approx(p.omega_max)  # scaled to the limit
    assert far.omega[0] > far.omega[1]  # the same arc, to the right
    close = pp.decide(_obs(0.22, 2, [_frame(0.22, 0.0, 0.0)], [_frame(0.22, p.safe_distance - 0.01, 0.0)]))
    assert sum(close.omega) < 0  # inside d_safe + margin: it backs off
    assert close.d_des == pytest.approx(p.desired_distance((0.0, 0.0)))


@pytest.mark.parametrize("leader", ["paper", "emergency_stop", "curve"])
def test_pure_pursuit_keeps_eq13_in_ground_truth(leader, run_local):
    """Its own rule keeps it d_safe + margin from its predecessor as seen: d_safe in ground truth."""
    over = [
        "controller.kind=pure_pursuit",
        f"leader.profile={leader!r}".replace("'", '"'),
        "platoon.followers=3",
    ]
    _, summary = run_local(load_config(None, over))
    p, followers = load_config(None, over).mpc_params(), summary["followers"].values()
    assert min(m["min_gap_m"] for m in followers) >= p.d_safe
    assert max(m["max_abs_omega"] for m in followers) <= p.omega_max + 1e-12
    # and it follows: the chain ends near its desired spacing, not parked far behind
    assert max(m["final_gap_m"] for m in followers) < p.d_safe + p.margin + p.eps + 0.05


def test_a_decision_needs_d_des():
    with pytest.raises(TypeError):
        Decision((0.0, 0.0))  # type: ignore[call-arg]
    assert math.isfinite(Decision((0.0, 0.0), 0.2).d_des)


def test_a_chain_change_forgets_the_old_predecessors_velocity():
    # Issue 35, item 6: after a switch from f1 to f2 the first velocity was (f2 - f1) / dt, about
    # 1.6 m/s here, and the prediction (hence the reference) ran away along it.
    cfg = load_config(None, ["platoon.followers=3", 'mpc.prediction="constant_velocity"'])
    ctrl = build(cfg, "f3")
    Ts = cfg.mpc.Ts
    own = [_frame(k * Ts, 0.30, 0.30) for k in range(3)]

    def obs(tick, pred, at):
        lead = [_frame(k * Ts, *at) for k in range(tick - 1, tick + 1)]
        return Observation(tick * Ts, tick, "f3", pred, {"f3": tuple(own[-2:]), pred: tuple(lead)}, {}, ())

    ctrl.decide(obs(1, "f1", (0.70, 0.30)))
    ctrl.decide(obs(2, "f1", (0.70, 0.30)))
    dec = ctrl.decide(obs(3, "f2", (0.52, 0.30)))
    ref = dec.diagnostics["reference"]
    # f2 stands still: the reference is d_des straight behind it (it was 0.18 m further back).
    assert abs(ref[0] - (0.52 - dec.d_des)) < 1e-6 and abs(ref[1] - 0.30) < 1e-6, (ref, dec.d_des)


def test_pure_pursuit_steers_by_its_predecessors_plan_over_a_radio():
    # Issue 36, item 7: with a radio its rows were byte for byte its camera rows, fallback NaN.
    from agents.local import LocalEngine
    from platoon.analysis.metrics import summary
    from platoon.control.registry import plan_warnings

    base = ["platoon.followers=3", "controller.kind=pure_pursuit", "sim.duration=8", "sim.seed=3"]
    runs = {}
    for name, extra in (("camera", []), ("radio", ["platoon.topology=predecessor", "radio.loss=0.3"])):
        cfg = load_config(None, [*base, *extra])
        res = LocalEngine(cfg, record=False).run()
        assert res.ok, (res.done, res.failed)
        runs[name] = res.kept
    assert runs["camera"].topic("cmd/f2") != runs["radio"].topic("cmd/f2")
    m = summary(runs["radio"])["followers"]
    for f in ("f1", "f2", "f3"):
        share = m[f]["fallback_share"]
        assert 0.0 < share < 1.0, (f, share)  # the plan steered it, but for the lost ones
        diags = runs["radio"].topic(f"mpc/{f}/diagnostics")
        used = [d for d in diags if d.get("fallback") is False]
        assert used and all(0.11 - 1e-9 <= d["plan_age"] <= cfg.radio.max_age for d in used)
    assert m["f3"]["min_gap_m"] > cfg.mpc.d_safe  # its own safety rule still holds, by the frames
    # The shipped kinds use plans; a kind that does not says so in the run's header.
    assert plan_warnings(cfg) == []
    mine = load_config(
        None, [*base, "platoon.topology=predecessor", "controller.kind=tests.control.test_protocol:Deaf"]
    )
    (line,) = plan_warnings(mine)
    assert line.startswith("f1, f2, f3 hear plans over the radio") and "Deaf" in line


class Deaf:
    """A controller that stands still and says nothing of plans."""

    def __init__(self, cfg, robot, rng) -> None:
        pass

    def decide(self, obs):
        return Decision((0.0, 0.0), 0.17, {})
