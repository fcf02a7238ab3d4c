import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from platoon.config import load_config
from platoon.problem.model import exact_step
from platoon.problem.obstacles import Obstacle
from platoon.sim.camera import CameraModel, interpolate
from platoon.sim.world import World

R, L = 0.0205, 0.053


def test_world_follows_eq4_exactly_without_disturbances():
    w = World(["a"], [[0.1, 0.2, 0.3]], r=R, l=L)
    pose = np.array([0.1, 0.2, 0.3])
    for _ in range(10):
        w.advance(np.array([[3.0, 5.0]]), 0.0275)
        pose = exact_step(pose, [3.0, 5.0], 0.0275, R, L)
    np.testing.assert_allclose(w.poses[0], pose, atol=1e-12)


def test_disturbances_lag_radius_and_slip():
    lagged = World(["a"], [[0, 0, 0]], r=R, l=L, lag=0.1)
    lagged.advance(np.array([[4.0, 4.0]]), 0.1)
    assert lagged.wheels[0, 0] == np.float64(4.0 * (1 - math.exp(-1.0)))
    big = World(["a"], [[0, 0, 0]], r=R, l=L, radius_error=0.1, slip=0.5)
    big.advance(np.array([[4.0, 4.0]]), 1.0)
    assert big.poses[0, 0] == np.float64(R * 1.1 * 0.5 * 4.0)


def test_collisions_are_reported_once_when_robots_touch():
    w = World(["a", "b"], [[0, 0, 0], [0.2, 0, math.pi]], r=R, l=L, robot_radius=0.035)
    events = []
    for _ in range(40):
        events += w.advance(np.array([[5.0, 5.0], [5.0, 5.0]]), 0.05)
    assert events == [("a", "b")]


def test_layout_grows_field_and_keeps_chain_inside():
    cfg = load_config(overrides=["platoon.followers=10"])
    poses, (fw, fh) = cfg.layout(10)
    assert poses[:, :2].min() >= 0.1 - 1e-12
    assert fw > cfg.camera.field_w and fh > cfg.camera.field_h
    gaps = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    np.testing.assert_allclose(gaps, cfg.platoon.gap)


def test_camera_quantises_adds_noise_and_drops_reproducibly():
    kw = dict(
        fps=30,
        field=(1.6, 1.2),
        resolution=(640, 480),
        noise_pos=0.0,
        noise_theta=0.0,
        latency=0.05,
        drop=0.0,
        seed=1,
    )
    cam = CameraModel(["a"], **kw)
    obs = cam.observe("a", 0.0, np.array([0.3011, 0.4, 0.2]))
    assert obs["x"] == (math.floor(0.3011 / 0.0025) + 0.5) * 0.0025 and obs["theta"] == 0.2
    assert cam.frames_until(0.1) == [0, 1, 2, 3]
    noisy = [CameraModel(["a"], **{**kw, "noise_pos": 0.001, "drop": 0.3}) for _ in range(2)]
    seqs = [[c.observe("a", k / 30, np.zeros(3)) for k in range(300)] for c in noisy]
    assert seqs[0] == seqs[1]
    kept = [o for o in seqs[0] if o is not None]
    assert 150 < len(kept) < 260
    assert 0.0005 < np.std([o["x"] for o in kept]) < 0.002


def test_interpolation_takes_the_short_way_round():
    p = interpolate(0.5, 0.0, np.array([0, 0, math.pi - 0.1]), 1.0, np.array([1, 0, -math.pi + 0.1]))
    assert p[2] == np.float64(math.pi)


def test_camera_faults_bursts_spikes_and_broken_poses():
    kw = dict(
        fps=30,
        field=(1.6, 1.2),
        resolution=(640, 480),
        noise_pos=0.0,
        noise_theta=0.0,
        latency=0.05,
        drop=0.0,
        seed=3,
        burst=0.05,
        burst_len=10,
        spike=0.1,
        spike_latency=0.2,
        bad=0.1,
    )
    cam = CameraModel(["a"], **kw)
    obs = [cam.observe("a", k / 30, np.array([0.5, 0.5, 0.0])) for k in range(3000)]
    lost = [o is None for o in obs]
    runs, n = [], 0
    for flag in lost + [False]:
        if flag:
            n += 1
        elif n:
            runs.append(n)
            n = 0
    assert max(runs) >= 10  # bursts of lost frames
    kept = [o for o in obs if o is not None]
    delays = {round(o["delay"], 9) for o in kept}
    assert delays == {0.05, 0.25}
    broken = [o for o in kept if not (0 <= o["x"] <= 1.6)]
    assert any(math.isnan(o["x"]) for o in broken) and any(o["x"] > 1.6 for o in broken)
    assert 0.05 < len(broken) / len(kept) < 0.15


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(st.floats(0, 0.6), st.floats(0, 0.6), st.floats(-math.pi, math.pi), st.floats(0.02, 0.05)),
        min_size=2,
        max_size=7,
    ),
    st.lists(st.tuples(st.floats(-6, 6), st.floats(-6, 6)), min_size=2, max_size=7),
    st.lists(
        st.one_of(
            st.builds(Obstacle, st.floats(0, 0.6), st.floats(0, 0.6), radius=st.floats(0.01, 0.1)),
            st.builds(
                Obstacle,
                st.floats(0, 0.6),
                st.floats(0, 0.6),
                w=st.floats(0.01, 0.2),
                h=st.floats(0.01, 0.2),
                theta=st.floats(-math.pi, math.pi),
            ),
        ),
        max_size=3,
    ),
)
def test_a_step_that_skips_the_queries_reports_the_touches_pymunk_finds(robots, wheels, obstacles):
    # The oracle: the same world asking pymunk at every step, as the world always did.
    n = min(len(robots), len(wheels))
    kw = dict(r=R, l=L, robot_radius=[r[3] for r in robots[:n]], obstacles=obstacles)
    names, poses = [f"r{i}" for i in range(n)], [r[:3] for r in robots[:n]]
    fast, oracle = World(names, poses, **kw), World(names, poses, **kw)
    oracle._near = lambda poses: True  # type: ignore[method-assign]
    cmd = np.array(wheels[:n])
    for _ in range(30):
        assert fast.advance(cmd, 0.05) == oracle.advance(cmd, 0.05)
    assert np.array_equal(fast.poses, oracle.poses)
