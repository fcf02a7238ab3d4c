"""Viewer node: the run live in Foxglove, through the Foxglove SDK's WebSocket server.

Every key of the run is served as a JSON channel (topic = key, the recording's JSON schema under
its ``platoon.*`` name), beside the channels :class:`platoon.io.scene.SceneBuilder` derives (the
same as in a recording).  The server's time is the sim time, so Foxglove's clock shows it.  The
viewer only listens: a run is the same with and without it.
"""

from __future__ import annotations

import json
import logging
from typing import Any

import foxglove
from foxglove.websocket import Capability

from agents.common import NodeContext
from platoon.config import Config
from platoon.io.messages import MAX_PAYLOAD, SCHEMAS, Keys, decode, encode, schema_for_key
from platoon.io.scene import Derived, SceneBuilder
from platoon.io.transport import Bus

log = logging.getLogger("agents.viewer")

_GENERIC = {"title": "platoon.Json", "type": "object"}


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` as (host, port); ValueError for anything else (port 0: any free one)."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"expected HOST:PORT (e.g. 127.0.0.1:8765), got {text!r}")
    return host.strip("[]"), int(port)


class Channels:
    """The server's channels, made as their topics first appear."""

    def __init__(self, context: foxglove.Context) -> None:
        self.context = context
        self._by_topic: dict[str, foxglove.Channel] = {}

    def key(self, key: str) -> foxglove.Channel:
        """The JSON channel of a key of the run."""
        channel = self._by_topic.get(key)
        if channel is None:
            body = SCHEMAS.get(schema_for_key(key) or "", _GENERIC)
            schema = foxglove.Schema(
                name=body["title"], encoding="jsonschema", data=json.dumps(body).encode()
            )
            channel = foxglove.Channel(key, schema=schema, message_encoding="json", context=self.context)
            self._by_topic[key] = channel
        return channel

    def derived(self, d: Derived) -> foxglove.Channel:
        """The channel of a derived message (its schema as the builder gives it)."""
        channel = self._by_topic.get(d.topic)
        if channel is None:
            channel = foxglove.Channel(
                d.topic, schema=d.schema, message_encoding=d.encoding, context=self.context
            )
            self._by_topic[d.topic] = channel
        return channel


def serve(cfg: Config, bus: Bus, keys: Keys, server: Any, context: foxglove.Context) -> int:
    """Serve the run's messages on ``server`` until the world says done; returns 0."""
    channels = Channels(context)
    scene = SceneBuilder.for_config(cfg.to_dict())
    sub = bus.subscribe(keys.all, size=1 << 20)
    put_url = bus.serve_latest(keys.viewer)
    bus.ready()
    put_url(encode({"url": f"ws://{server.host}:{server.port}"}))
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
        channels.key(key).log(payload, log_time=log_ns)
        for d in scene.feed(key, msg):
            channels.derived(d).log(d.payload, log_time=d.log_ns)
        if key == keys.clock and log_ns is not None:
            server.broadcast_time(log_ns)
        if key == keys.done and msg is not None:
            return 0


class _Server:
    """The SDK's server with the host it was asked to bind (the SDK reports only the port)."""

    def __init__(self, host: str, port: int, name: str, context: foxglove.Context) -> None:
        self.host = host
        self._server = foxglove.start_server(
            name=name, host=host, port=port, capabilities=[Capability.Time], context=context
        )

    @property
    def port(self) -> int:
        return self._server.port

    def broadcast_time(self, ns: int) -> None:
        self._server.broadcast_time(ns)

    def stop(self) -> None:
        self._server.stop()


def main(ctx: NodeContext, address: str) -> int:
    """The viewer process: a Foxglove server on ``address`` (HOST:PORT), fed from Zenoh."""
    host, port = parse_address(address)
    context = foxglove.Context()
    server = _Server(host, port, f"platoon run {ctx.run}", context)
    log.info("Foxglove server on ws://%s:%d", host, server.port)
    try:
        with ctx.bus("viewer") as bus:
            return serve(ctx.cfg, bus, ctx.keys, server, context)
    finally:
        server.stop()
