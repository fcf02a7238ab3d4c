"""Where the robots start and how much floor the camera sees (pure; no pymunk)."""

from __future__ import annotations

import math

import numpy as np

from platoon.config import Config

__all__ = ["platoon_layout"]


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
