"""Obstacles (issue 26): geometry against pymunk's own, config tables, the world's collisions."""

import math

import numpy as np
import pymunk
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from platoon.config import ConfigError, load_config
from platoon.control.registry import check_plugins
from platoon.problem.obstacles import Obstacle, clearance, nearest_point
from platoon.sim.world import World

coord = st.floats(-1.0, 1.0)
size = st.floats(0.01, 0.5)


def _pymunk(ob: Obstacle) -> pymunk.Shape:
    body = pymunk.Body(body_type=pymunk.Body.STATIC)
    shape = pymunk.Circle(body, ob.radius, (ob.x, ob.y)) if ob.is_circle else pymunk.Poly(body, ob.corners())
    shape.cache_bb()  # its vertices placed, as a space does on adding it
    return shape


@settings(max_examples=300, deadline=None)
@given(coord, coord, size, size, st.floats(-math.pi, math.pi), coord, coord, st.booleans())
def test_clearance_and_nearest_point_are_pymunks(x, y, a, b, theta, px, py, circle):
    """Signed distance and nearest point of circles and boxes: pymunk's point query (an oracle)."""
    ob = Obstacle(x, y, radius=a) if circle else Obstacle(x, y, w=a, h=b, theta=theta)
    q = _pymunk(ob).point_query((px, py))
    assert float(clearance(ob, px, py)) == pytest.approx(q.distance, abs=1e-9)
    if q.distance > 1e-9:  # outside: the nearest point of the boundary
        assert nearest_point(ob, px, py) == pytest.approx(tuple(q.point), abs=1e-9)


def test_obstacle_tables_round_trip_and_bad_ones_are_one_line(tmp_path):
    path = tmp_path / "ob.toml"
    path.write_text(
        "[[world.obstacles]]\nx = 0.5\ny = 0.6\nradius = 0.05\n"
        "[[world.obstacles]]\nx = 1.0\ny = 0.3\nw = 0.2\nh = 0.1\ntheta = 0.3\n"
    )
    cfg = load_config(path)
    want = (Obstacle(0.5, 0.6, radius=0.05), Obstacle(1.0, 0.3, w=0.2, h=0.1, theta=0.3))
    assert cfg.world.obstacles == want
    assert cfg.to_dict()["world"]["obstacles"] == [
        {"x": 0.5, "y": 0.6, "radius": 0.05},
        {"x": 1.0, "y": 0.3, "w": 0.2, "h": 0.1, "theta": 0.3},
    ]
    assert "obstacles" not in load_config(None).to_dict()["world"]  # none: the bytes as before
    for bad, match in [
        ("[{x=1,y=1,radius=-0.1}]", r"world\.obstacles\[0\]\.radius: expected a positive number"),
        ("[{x=1,y=1,radius=0.1},{x=1,y=1,w=0.1}]", r"world\.obstacles\[1\]: missing h"),
        ("[{x=1,y=1,radius=0.1,z=0}]", r"unknown key 'z'"),
        ("[{x=nan,y=1,radius=0.1}]", r"world\.obstacles\[0\]\.x: expected a number"),
        ("0.5", r"expected a list of \[\[world\.obstacles\]\] tables"),
    ]:
        with pytest.raises(ConfigError, match=match) as err:
            load_config(None, [f"world.obstacles={bad}"])
        assert "\n" not in str(err.value)


def test_a_leader_path_into_an_obstacle_is_refused_naming_it_and_the_time():
    # The paper's leader passes (0.91, 0.57) about 6 s in.
    two = "world.obstacles=[{x=0.1,y=1.1,radius=0.05},{x=0.91,y=0.57,radius=0.02}]"
    named = r"runs into obstacle1 \(circle at \(0\.91, 0\.57\).*at t = [56]\.\d\d s"
    with pytest.raises(ConfigError, match=named):
        check_plugins(load_config(None, [two]))
    check_plugins(load_config(None, ["world.obstacles=[{x=0.1,y=1.1,radius=0.05}]"]))  # clear of it


def test_the_world_counts_a_robot_touching_an_obstacle_once_per_touch():
    obs = [Obstacle(0.3, 0.0, radius=0.05), Obstacle(0.8, 1.0, w=0.1, h=0.1, theta=0.5)]
    w = World(["a", "b"], [[0, 0, 0], [0.5, 1.0, 0.0]], r=0.02, l=0.05, obstacles=obs)
    touches = []
    for _ in range(150):
        touches += w.advance(np.array([[5.0, 5.0], [5.0, 5.0]]), 0.02)
    # a reaches the circle's rim at x = 0.3 - 0.05 - 0.035 and leaves it; b the box likewise
    assert sorted(touches) == [("a", "obstacle0"), ("b", "obstacle1")]
