"""Viewer node: the run live in Foxglove, through the Foxglove SDK's WebSocket server.

Every key of the run is served as a JSON channel (topic = key, the recording's JSON schema under
its ``platoon.*`` name), beside the channels :class:`platoon.io.scene.SceneBuilder` derives (the
same as in a recording).  The server's time is the sim time, so Foxglove's clock shows it.  The
viewer only listens: a run is the same with and without it.
"""

from __future__ import annotations

import logging
from typing import Any

from agents.common import NodeContext
from platoon.config import Config
from platoon.io.live import LiveServer
from platoon.io.messages import MAX_PAYLOAD, Keys, decode, encode, per_robot
from platoon.io.scene import SceneBuilder
from platoon.io.transport import Bus, parse_address

__all__ = ["parse_address", "serve", "main"]

log = logging.getLogger("agents.viewer")


def serve(cfg: Config, bus: Bus, keys: Keys, server: LiveServer) -> int:
    """Serve the run's messages on ``server`` until the world says done; returns 0."""
    channels = server.channels
    scene = SceneBuilder.for_config(cfg.to_dict())
    sub = bus.subscribe(keys.all, size=1 << 20)
    put_url = bus.serve_latest(keys.viewer)
    bus.ready()
    # Nothing waits for the viewer, so it may come up before the recorder: its first messages
    # (what it is, its address) go out once the recorder listens, or the recording lacks them.
    bus.wait_alive(["recorder"], cfg.run.startup_timeout)
    put_url(encode({"url": server.url}))
    while True:
        key, payload = sub.recv()
        if key == keys.viewer or len(payload) > MAX_PAYLOAD:
            continue
        try:
            msg: dict[str, Any] | None = decode(payload)
        except ValueError:
            msg = None
        t = msg.get("t") if msg is not None else None
        log_ns = int(round(t * 1e9)) if isinstance(t, (int, float)) and t == t and abs(t) < 1e9 else None
        poses = per_robot(key, payload)  # every robot's pose of an instant: on its own channel
        items: list[tuple[str, int | None, bytes]] = [
            (topic, int(round(at * 1e9)), data) for topic, at, data in poses or []
        ]
        for topic, ns, data in items or [(key, log_ns, payload)]:
            channels.key(topic).log(data, log_time=ns)
        for d in scene.feed(key, msg):
            channels.derived(d).log(d.payload, log_time=d.log_ns)
        if key == keys.clock and log_ns is not None:
            server.broadcast_time(log_ns)
        if key == keys.done and msg is not None:
            return 0


def main(ctx: NodeContext) -> int:
    """The viewer: a Foxglove server on ``ctx.foxglove`` (HOST:PORT), fed from the node's bus."""
    host, port = parse_address(ctx.foxglove)
    server = LiveServer(host, port, f"platoon run {ctx.run}")
    log.info("Foxglove server on %s", server.url)
    try:
        with ctx.bus("viewer") as bus:
            return serve(ctx.cfg, bus, ctx.keys, server)
    finally:
        server.stop()
