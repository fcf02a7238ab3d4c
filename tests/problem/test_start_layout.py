"""Where robots start (issue 26): inside the field on every side, given poses kept."""

import math

import numpy as np
import pytest

from platoon.config import ConfigError, load_config
from platoon.problem.layout import EDGE, start_poses


@pytest.mark.parametrize("theta", [0.0, math.pi / 2, math.pi, -math.pi / 2, 0.4, 2.5, -2.0])
def test_an_automatic_layout_keeps_every_robot_inside_the_field_on_every_side(theta):
    """K = 20 behind a leader near a corner, every heading: shifted or grown, never outside."""
    for lead in [(0.2, 0.2), (1.5, 1.1), (0.2, 1.1), (1.5, 0.2)]:
        poses, (w, h) = start_poses((*lead, theta), 0.2, 20, (1.6, 1.2))
        assert (poses[:, :2] >= EDGE - 1e-12).all() and (poses[:, 0] <= w - EDGE + 1e-12).all()
        assert (poses[:, 1] <= h - EDGE + 1e-12).all() and w >= 1.6 and h >= 1.2
        gaps = np.hypot(*np.diff(poses[:, :2], axis=0).T)
        assert gaps == pytest.approx(0.2)  # still a chain, gap apart


def test_the_paper_layout_is_unchanged_and_given_poses_are_kept():
    poses, field = start_poses((0.45, 0.30, 0.4), 0.2, 1, (1.6, 1.2))
    behind = [0.45 - 0.2 * math.cos(0.4), 0.30 - 0.2 * math.sin(0.4), 0.4]
    assert field == (1.6, 1.2) and poses[1].tolist() == behind
    poses, field = start_poses((0.45, 0.30, 0.4), 0.2, 2, (1.6, 1.2), {1: (1.0, 1.0, math.pi)})
    assert poses[1].tolist() == [1.0, 1.0, math.pi] and poses[2][0] == pytest.approx(1.2)


def test_k20_on_paper_toml_starts_inside_its_field():
    cfg = load_config(None, ["platoon.followers=20"])
    poses, (w, h) = cfg.layout()
    assert (poses[:, :2] >= 0).all() and (poses[:, 0] <= w).all() and (poses[:, 1] <= h).all()


def test_a_given_start_outside_the_field_is_one_line():
    with pytest.raises(ConfigError, match=r"robots\.f1\.start \(1\.7, 0\.5, 0\) is outside the camera field"):
        load_config(None, ["robots.f1.start.x=1.7", "robots.f1.start.y=0.5"])
