import math

import numpy as np
import pytest

from platoon.control.mpc import MPCParams


def random_case(rng: np.random.Generator, params: MPCParams, i: int):
    """A seeded (state, leader) pair: moving frame on even i, world frame on odd i."""
    N = params.horizon
    if i % 2 == 0:
        x = y = th = 0.0
    else:
        x, y = rng.uniform(-1, 1, 2)
        th = rng.uniform(-3 * math.pi, 3 * math.pi)  # headings beyond one turn, too
    w = rng.uniform(params.omega_min, params.omega_max, 2)
    ang = rng.uniform(-math.pi, math.pi)
    dist = rng.uniform(0.02, 0.4)
    lead = np.array([x, y]) + dist * np.array([math.cos(ang), math.sin(ang)])
    vel = rng.uniform(-0.12, 0.12, 2) if rng.random() < 0.5 else np.zeros(2)
    leader = lead + vel * params.Ts * np.arange(1, N + 1)[:, None]
    return np.array([x, y, th, *w]), leader


def connect_when_up(endpoint: str, tries: int = 100):
    """A client session on ``endpoint`` once a router listens there (it comes up within a moment)."""
    import time

    from platoon.io.bus import open_client

    for _ in range(tries):
        try:
            return open_client(endpoint)
        except Exception:  # noqa: BLE001 - not listening yet
            time.sleep(0.05)
    raise AssertionError(f"no router on {endpoint}")


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
