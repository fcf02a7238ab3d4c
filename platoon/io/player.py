"""Play a recording back onto Zenoh at its recorded pace, like a bag player."""

from __future__ import annotations

import time
from collections.abc import Callable

import zenoh

from platoon.io.bus import free_port, open_router
from platoon.io.recording import Recording

__all__ = ["play"]


def play(
    rec: Recording,
    *,
    rate: float = 1.0,
    listen: str | None = None,
    announce: Callable[[str], None] | None = None,
    settle: float = 0.5,
) -> int:
    """Publish every recorded message on its key, spaced by sim time / ``rate`` (0: no pause).

    Opens a router on ``listen`` (default a free loopback port) that other nodes connect to;
    waits ``settle`` seconds for them first.  Returns the number of messages published.
    """
    endpoint = listen or f"tcp/127.0.0.1:{free_port()}"
    session = open_router(endpoint)
    if announce is not None:
        announce(endpoint)
    msgs = sorted((lt, topic, data) for topic, items in rec.messages.items() for lt, _, data in items)
    try:
        pubs: dict[str, zenoh.Publisher] = {}
        time.sleep(settle)
        t0_wall = time.monotonic()
        t0_log = msgs[0][0] if msgs else 0
        for lt, topic, data in msgs:
            if rate > 0:
                pause = t0_wall + (lt - t0_log) / 1e9 / rate - time.monotonic()
                if pause > 0:
                    time.sleep(pause)
            pub = pubs.get(topic)
            if pub is None:
                pub = pubs[topic] = session.declare_publisher(topic)
            pub.put(data)
        for pub in pubs.values():
            pub.undeclare()
        return len(msgs)
    finally:
        session.close()
