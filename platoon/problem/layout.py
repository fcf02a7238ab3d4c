"""Where the robots start and how much floor the camera sees, and the margin that sensing calls for.

Pure geometry on numbers: the config (:meth:`platoon.config.Config.layout`,
:meth:`platoon.config.Config.sensing_margin`) feeds it its fields, and the world, the camera and
the controllers all take the same answer from there.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

__all__ = ["measurement_margin", "start_poses"]

#: How far inside the camera field a robot starts [m].
EDGE = 0.1


def start_poses(
    leader: tuple[float, float, float],
    gap: float,
    followers: int,
    field: tuple[float, float],
    given: Mapping[int, tuple[float, float, float]] | None = None,
    *,
    fixed: bool = False,
) -> tuple[np.ndarray, tuple[float, float]]:
    """Start poses (K+1, 3) [m, m, rad] and the camera field (w, h) [m] that holds them.

    The leader starts at ``leader`` and each follower ``gap`` [m] behind the robot ahead of it
    (behind its ``given`` pose, if it has one: robot index -> pose, kept as given).  A chain
    with no given pose that would start within ``EDGE`` of the field's low side is shifted in,
    and the field grows by as much to keep the leader's course in view; one that would start
    past its high side grows the field there (the camera's pixel count stays, so each pixel
    covers more).  Given poses stay where they are, so nothing is shifted nor grown then (a robot
    left outside the field is the config's to move).  ``fixed`` (``platoon.fit = "fixed"``): the
    leader's pose is a world coordinate too: nothing is shifted, the field only grows past its
    high sides.
    """
    given = dict(given or {})
    x, y, th = leader
    rows = []
    for k in range(followers + 1):
        if k in given:
            x, y, th = given[k]
        elif k > 0:
            x, y = x - gap * math.cos(th), y - gap * math.sin(th)
        rows.append([x, y, th])
    poses = np.array(rows) if given else _in_line(leader, gap, followers)
    if given:
        return poses, field
    shift = np.zeros(2) if fixed else np.maximum(EDGE - poses[:, :2].min(axis=0), 0.0)
    poses[:, :2] += shift
    w = max(field[0], field[0] + shift[0], float(poses[:, 0].max()) + EDGE)
    h = max(field[1], field[1] + shift[1], float(poses[:, 1].max()) + EDGE)
    return poses, (w, h)


def _in_line(leader: tuple[float, float, float], gap: float, followers: int) -> np.ndarray:
    """Every robot ``gap`` behind the one ahead on the leader's heading (the paper's start)."""
    x, y, th = leader
    rows = [[x - k * gap * math.cos(th), y - k * gap * math.sin(th), th] for k in range(followers + 1)]
    return np.array(rows)


def measurement_margin(
    field: tuple[float, float],
    pixels: tuple[int, int],
    noise_pos: float,
    age: float,
    Ts: float,
    backs_at_full_speed: bool,
    full_speed: float,
) -> float:
    """The measurement margin on Eq. 13 that a camera calls for [m].

    A follower keeps d_safe from where it *believes* its predecessor is; the true gap can be
    smaller by the error of that belief, for both robots of the pair:

    * pixels: a pose is its pixel's centre, off by up to half a pixel per axis, so along the
      line between the two robots by up to ``hypot(px_x, px_y) / 2`` each, ``hypot(px_x, px_y)``
      for the pair (the pixel size px is the field [m] over the resolution ``pixels``);
    * noise: three sigma of ``noise_pos`` [m] per robot along the line, ``3 sqrt(2) sigma`` for
      the pair (independent);
    * age: the newest frame is up to ``age`` [s] old (latency + 1/fps).  The follower's own pose
      is rolled forward by its commands, but the predecessor may have moved towards it meanwhile.
      A follower that backs only to undo an intrusion into its own tightened gap (back-off rules
      "minimal" and "safety") backs at most the error above within one period Ts [s]: at most
      ``error / Ts`` for ``age`` seconds.  One that backs at full speed ("always") may back at
      ``full_speed`` = r omega_max [m/s].

    So ``margin = error (1 + age / Ts)``, or ``error + full_speed age``.
    """
    size = math.hypot(field[0] / pixels[0], field[1] / pixels[1])
    error = size + 3.0 * math.sqrt(2.0) * noise_pos
    if backs_at_full_speed:
        return error + full_speed * age
    return error * (1.0 + age / Ts)
