"""Serving a run to Foxglove: the SDK's WebSocket server and the channels it carries.

The viewer node (a live run) and the player (a recording) both serve through these, so a live
run and a played one look alike in Foxglove.
"""

from __future__ import annotations

import json

import foxglove
from foxglove.websocket import Capability

from platoon.io.messages import SCHEMAS, schema_for_key
from platoon.io.scene import Derived

__all__ = ["LiveServer", "Channels"]

_GENERIC = {"title": "platoon.Json", "type": "object"}


class LiveServer:
    """A Foxglove WebSocket server on ``host:port`` whose clock the caller sets (sim time).

    Parameters
    ----------
    host, port : str, int
        Where to listen (port 0: any free one; :attr:`url` says which).
    name : str
        The server's name, as Foxglove shows it.
    """

    def __init__(self, host: str, port: int, name: str) -> None:
        self.host = host
        self.context = foxglove.Context()
        self._server = foxglove.start_server(
            name=name, host=host, port=port, capabilities=[Capability.Time], context=self.context
        )
        self.channels = Channels(self.context)

    @property
    def port(self) -> int:
        """The port it listens on."""
        return self._server.port

    @property
    def url(self) -> str:
        """``ws://HOST:PORT``, what to open in Foxglove."""
        return f"ws://{self.host}:{self.port}"

    def broadcast_time(self, ns: int) -> None:
        """Set the clock every client shows [ns]."""
        self._server.broadcast_time(ns)

    def stop(self) -> None:
        """Stop serving."""
        self._server.stop()


class Channels:
    """A server's channels, made as their topics first appear."""

    def __init__(self, context: foxglove.Context) -> None:
        self.context = context
        self._by_topic: dict[str, foxglove.Channel] = {}

    def get(self, topic: str, schema: foxglove.Schema, encoding: str) -> foxglove.Channel:
        """The channel of ``topic`` (made with ``schema`` and ``encoding`` the first time)."""
        channel = self._by_topic.get(topic)
        if channel is None:
            channel = foxglove.Channel(topic, schema=schema, message_encoding=encoding, context=self.context)
            self._by_topic[topic] = channel
        return channel

    def key(self, key: str) -> foxglove.Channel:
        """The JSON channel of a key of a run, under its ``platoon.*`` schema."""
        if key not in self._by_topic:
            body = SCHEMAS.get(schema_for_key(key) or "", _GENERIC)
            schema = foxglove.Schema(
                name=body["title"], encoding="jsonschema", data=json.dumps(body).encode()
            )
            return self.get(key, schema, "json")
        return self._by_topic[key]

    def derived(self, d: Derived) -> foxglove.Channel:
        """The channel of a derived message (its schema as the scene builder gives it)."""
        return self.get(d.topic, d.schema, d.encoding)
