"""Fixtures shared by the tests."""

import time

import numpy as np
import pytest


@pytest.fixture
def rng():
    """The random generator of the randomised solver tests (fixed seed)."""
    return np.random.default_rng(12345)


@pytest.fixture
def connect_when_up():
    """``connect(endpoint)``: a client session once a router listens there; closed afterwards."""
    from platoon.io.bus import open_client

    sessions = []

    def connect(endpoint: str, tries: int = 100):
        for _ in range(tries):
            try:
                session = open_client(endpoint)
            except Exception:  # noqa: BLE001 - not listening yet
                time.sleep(0.05)
                continue
            sessions.append(session)
            return session
        raise AssertionError(f"no router on {endpoint}")

    yield connect
    for session in sessions:
        if not session.is_closed():
            session.close()
