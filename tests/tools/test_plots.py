"""Figures a reader can tell apart: one look per robot, the same in every figure of a report."""

import pytest

from platoon.analysis.plots import robot_styles
from platoon.problem.chain import robot_names


@pytest.mark.parametrize("followers", [1, 8, 10, 11, 20, 21, 64])
def test_no_two_robots_look_alike(followers):
    names = robot_names(followers)
    styles = robot_styles(names)
    looks = {
        (tuple(s["color"]) if not isinstance(s["color"], str) else s["color"], s["ls"])
        for s in styles.values()
    }
    assert len(looks) == len(names)
    assert styles["leader"]["color"] == "black"
    # Within one palette round every follower has its own colour (line styles only past it).
    round_ = 10 if followers <= 10 else 20
    colours = [tuple(styles[n]["color"]) for n in names[1 : 1 + min(followers, round_)]]
    assert len(set(colours)) == len(colours)


def test_a_robot_keeps_its_look_however_it_is_asked():
    assert (
        robot_styles(robot_names(8))["f5"] == robot_styles(["leader", *[f"f{k}" for k in range(1, 9)]])["f5"]
    )
