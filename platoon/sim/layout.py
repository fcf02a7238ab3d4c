"""Where the robots start and how much floor the camera sees (pure; no pymunk)."""

from __future__ import annotations

import math

import numpy as np

from platoon.config import Config

__all__ = ["platoon_layout", "sensing_margin"]


def platoon_layout(cfg: Config, followers: int) -> tuple[np.ndarray, tuple[float, float]]:
    """Start poses (K+1, 3) and the camera field (w, h) [m] that holds them.

    The leader starts where the config says and each follower ``gap`` behind it; a long chain
    that would start outside the field is shifted in, and the field grows to keep the leader's
    course in view (the camera's pixel count stays, so each pixel covers more).
    """
    x, y, th = cfg.leader.x, cfg.leader.y, cfg.leader.theta
    g = cfg.platoon.gap
    poses = np.array([[x - k * g * math.cos(th), y - k * g * math.sin(th), th] for k in range(followers + 1)])
    margin = 0.1
    shift = np.maximum(margin - poses[:, :2].min(axis=0), 0.0)
    poses[:, :2] += shift
    w = max(cfg.camera.field_w, cfg.camera.field_w + shift[0])
    h = max(cfg.camera.field_h, cfg.camera.field_h + shift[1])
    return poses, (w, h)


def sensing_margin(cfg: Config) -> float:
    """The measurement margin on Eq. 13 that the configured sensing calls for [m].

    A follower keeps d_safe from where it *believes* its predecessor is; the true gap can be
    smaller by the error of that belief, for both robots of the pair:

    * pixels: a pose is its pixel's centre, off by up to half a pixel per axis, so along the
      line between the two robots by up to ``hypot(px_x, px_y) / 2`` each, ``hypot(px_x, px_y)``
      for the pair (the pixel size px is the field, grown with the chain, over the resolution);
    * noise: three sigma of ``camera.noise_pos`` per robot along the line, ``3 sqrt(2) sigma``
      for the pair (independent);
    * age: the newest frame is up to ``latency + 1/fps`` old.  The follower's own pose is
      rolled forward by its commands, but the predecessor may have moved towards it meanwhile.
      Under the back-off rules "minimal" and "safety" it backs only to undo an intrusion into
      its own tightened gap, which is at most the error above, within one period: at most
      ``error / Ts`` for ``age`` seconds.  Under "always" it may back at full speed,
      ``r omega_max``.

    So ``margin = error (1 + age / Ts)`` ("minimal", "safety") or ``error + r omega_max age``.
    The paper's default camera gives 19 mm for a chain of 10 (4.8 mm pixels) and 27 mm for 20.
    """
    cam = cfg.camera
    _, (w, h) = platoon_layout(cfg, cfg.platoon.followers)
    pixels = math.hypot(w / cam.width_px, h / cam.height_px)
    error = pixels + 3.0 * math.sqrt(2.0) * cam.noise_pos
    age = cam.latency + 1.0 / cam.fps
    if cfg.mpc.back_off == "always":
        return error + cfg.robot.r * cfg.mpc.omega_max * age
    return error * (1.0 + age / cfg.mpc.Ts)
