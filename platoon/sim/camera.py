"""The overhead camera emulator (pure): which frames exist, and what each one sees.

Frames are captured at ``k / fps``.  The true pose at a capture instant is interpolated between
the world's substep poses, quantised to the pixel grid (resolution over the field), disturbed by
Gaussian noise and, with probability ``drop``, lost.  A frame captured at ``t`` is delivered at
``t + latency``.  Noise is drawn from one generator per robot, seeded from the run's seed and
the robot's index, so a run's frames depend only on its seed and config.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from platoon.config import Config
from platoon.problem.chain import robot_names

__all__ = ["CameraModel", "interpolate"]


class CameraModel:
    """Observation model of one camera over several robots.

    Parameters
    ----------
    names : list of str
    fps : float
        Frame rate [Hz].
    field : (float, float)
        Field size (w, h) [m] covered by ``resolution`` pixels.
    resolution : (int, int)
        (width_px, height_px).
    noise_pos, noise_theta : float
        Gaussian noise sigma [m], [rad].
    latency : float
        Capture to delivery [s].
    drop : float
        Probability that a frame is lost.
    seed : int
    """

    def __init__(
        self,
        names,
        *,
        fps: float,
        field,
        resolution,
        noise_pos: float,
        noise_theta: float,
        latency: float,
        drop: float,
        seed: int,
        burst: float = 0.0,
        burst_len: int = 10,
        spike: float = 0.0,
        spike_latency: float = 0.2,
        bad: float = 0.0,
    ) -> None:
        self.names = list(names)
        self.period = 1.0 / fps
        # Python floats, not numpy's (a layout's field may be): the same values, and a frame of
        # plain floats goes straight through the JSON encoder.
        self.px = (float(field[0]) / resolution[0], float(field[1]) / resolution[1])
        self.noise_pos = noise_pos
        self.noise_theta = noise_theta
        self.latency = latency
        self.drop = drop
        self.burst, self.burst_len = burst, burst_len
        self.spike, self.spike_latency = spike, spike_latency
        self.bad = bad
        self.field = (float(field[0]), float(field[1]))
        self._burst_left = {n: 0 for n in names}
        self._rng = {n: np.random.default_rng([seed, i]) for i, n in enumerate(self.names)}
        self.next_frame = 0

    @classmethod
    def from_config(cls, cfg: Config) -> CameraModel:
        """The camera a run's config describes, over every robot and the field they start in."""
        c = cfg.camera
        _, field = cfg.layout()
        faults = {k: getattr(c, k) for k in ("drop", "burst", "burst_len", "spike", "spike_latency", "bad")}
        return cls(
            robot_names(cfg.platoon.followers),
            fps=c.fps,
            field=field,
            resolution=(c.width_px, c.height_px),
            noise_pos=c.noise_pos,
            noise_theta=c.noise_theta,
            latency=c.latency,
            seed=cfg.sim.seed,
            **faults,
        )

    def frame_time(self, k: int) -> float:
        """Capture instant of frame ``k`` [s]."""
        return k * self.period

    def frames_until(self, t: float) -> list[int]:
        """Frames captured at or before ``t`` not yet taken; advances the frame counter."""
        out = []
        while self.frame_time(self.next_frame) <= t + 1e-9:
            out.append(self.next_frame)
            self.next_frame += 1
        return out

    def observe(self, name: str, t: float, pose: Sequence[float]) -> dict | None:
        """The observed pose of robot ``name`` at capture ``t``, or None if the frame is lost.

        The generator draws the same numbers whether or not the frame is kept, so a drop does
        not shift the noise of later frames.  A kept frame carries ``delay``: its latency,
        spikes included.  A broken frame has a NaN or an out-of-field position.
        """
        rng = self._rng[name]
        # Python floats, not numpy scalars: the same values, a third of the arithmetic's cost.
        n = rng.standard_normal(3).tolist()
        u_drop, u_burst, u_spike, u_bad, u_kind = rng.random(5).tolist()
        if self._burst_left[name] > 0:
            self._burst_left[name] -= 1
            return None
        if u_burst < self.burst:
            self._burst_left[name] = self.burst_len - 1
            return None
        if u_drop < self.drop:
            return None
        delay = self.latency + (self.spike_latency if u_spike < self.spike else 0.0)
        px, py, pth = map(float, pose)
        x = (math.floor(px / self.px[0]) + 0.5) * self.px[0] + self.noise_pos * n[0]
        y = (math.floor(py / self.px[1]) + 0.5) * self.px[1] + self.noise_pos * n[1]
        th = pth + self.noise_theta * n[2]
        th = math.atan2(math.sin(th), math.cos(th))
        if u_bad < self.bad:
            x = float("nan") if u_kind < 0.5 else self.field[0] + 1.0
        return {"t": round(t, 9), "x": x, "y": y, "theta": th, "robot": name, "delay": delay}


def interpolate(
    t: float, t0: float, p0: Sequence[float], t1: float, p1: Sequence[float]
) -> tuple[float, float, float]:
    """Pose (x, y, theta) at ``t`` between two poses (heading unwrapped along the shorter turn)."""
    x0, y0, th0 = map(float, p0)
    x1, y1, th1 = map(float, p1)
    if t1 <= t0:
        return x1, y1, th1
    a = (t - t0) / (t1 - t0)
    dth = (th1 - th0 + math.pi) % (2 * math.pi) - math.pi
    return x0 + a * (x1 - x0), y0 + a * (y1 - y0), th0 + a * dth
