"""The run's router: listening where it was asked, and what it serves and watches from the start.

The launcher's own Zenoh session is the run's router.  Before any node starts it subscribes to
the keys the supervisor reads and serves the run's config (every node checks its own against
it) and, once there is one, the world's done.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path
from typing import Any

import zenoh

from platoon.config import Config, config_hash
from platoon.errors import UsageError
from platoon.io.auth import RunAuth, access_control
from platoon.io.bus import free_port, open_router
from platoon.io.graph import RunGraph
from platoon.io.messages import encode
from platoon.io.transport import endpoint_host

__all__ = ["RunRouter", "answer_done", "fifo", "open_listening"]

log = logging.getLogger(__name__)


def open_listening(listen: str | None, **secure) -> tuple[zenoh.Session, str]:
    """A router on ``listen``, or on a free loopback port (another one if it was taken meanwhile)."""
    if listen is not None:
        try:
            return open_router(listen, **secure), listen
        except zenoh.ZError as exc:
            log.debug("listen on %s: %s", listen, exc)
            raise UsageError(
                f"--listen: cannot listen on {listen} (in use, or not an address of this host)"
            ) from None
    for attempt in range(1, 5):
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        try:
            return open_router(endpoint, **secure), endpoint
        except zenoh.ZError:
            log.debug("port of %s taken meanwhile (attempt %d)", endpoint, attempt)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    return open_router(endpoint, **secure), endpoint  # the fifth attempt: its error is the caller's


def fifo() -> zenoh.handlers.FifoChannel:
    """A FIFO handler deep enough for a run's messages between two looks."""
    return zenoh.handlers.FifoChannel(1 << 16)


class RunRouter:
    """The run's router, secured as the config asks, with its subscribers and queryables declared.

    Parameters
    ----------
    cfg : Config
        The run's config (served to every node that asks; ``run.secure`` makes credentials).
    graph : RunGraph
        The run's nodes: one credential each, and the access rules (``run.secure``).
    auth_folder : Path
        Where the run's credentials (and made certificates) go.
    listen : str, optional
        Endpoint to listen on; default a free port on ``tcp/127.0.0.1``.
    tls_dir : Path, optional
        With ``listen`` on ``tls/``: the router's certificates; default made for the run.
    external : tuple of str
        Nodes started elsewhere (each gets a client certificate when certificates are made).
    done : callable
        The world's done message so far (None before it): served to a node restarted late.
    """

    def __init__(
        self,
        cfg: Config,
        graph: RunGraph,
        auth_folder: Any,
        *,
        listen: str | None,
        tls_dir: Any,
        external: tuple[str, ...],
        done: Any,
    ) -> None:
        self.keys = graph.keys
        self.auth: RunAuth | None = None
        self.session: zenoh.Session | None = None
        self._decls: list[Any] = []
        #: a folder of certificates made for this run (removed with it, as the credentials are)
        self._made: Path | None = None
        try:
            self._open(cfg, graph, auth_folder, listen, tls_dir, external)
            self._declare(cfg, done)
        except BaseException:
            self.close()
            raise

    def _open(
        self,
        cfg: Config,
        graph: RunGraph,
        auth_folder: Any,
        listen: str | None,
        tls_dir: Any,
        external: tuple,
    ) -> None:
        """Credentials (``run.secure``), certificates (``tls/``), then the session itself."""
        secure: dict[str, Any] = {}
        if cfg.run.secure:
            clients = [graph.ros2.client] if graph.ros2 is not None else []
            self.auth = RunAuth(auth_folder, graph.names + clients)
            secure = {"auth": self.auth.router_auth(), "acl": access_control(graph)}
        #: where the run's own nodes connect, if not the listen endpoint (loopback beside TLS)
        self.local: str | None = None
        if listen is not None and listen.startswith("tls/"):
            from platoon.io.tls import make_run_pki, router_tls

            if tls_dir is None:
                self._made = Path(auth_folder)
                tls_dir = make_run_pki(auth_folder, endpoint_host(listen), list(external))["router"]
            secure["tls"] = router_tls(tls_dir)
            self.local = f"tcp/127.0.0.1:{free_port()}"
            secure["also"] = [self.local]
        self.session, self.endpoint = open_listening(listen, **secure)

    def _declare(self, cfg: Config, done: Any) -> None:
        """The supervisor's subscribers, the config's and the done's queryables."""
        assert self.session is not None
        keys = self.keys
        session = self.session
        self.clock, self.done, self.viewer, self.events, self.ready = (
            session.declare_subscriber(key, fifo())
            for key in (keys.clock, keys.done, keys.viewer, keys.events, keys.camera_ready)
        )
        self._decls += [self.clock, self.done, self.viewer, self.events, self.ready]
        # Every node, local or remote, checks its config against this (or takes it) before it
        # declares itself: a node with another config cannot join the run unseen.
        served = encode({"config": cfg.to_dict(), "hash": config_hash(cfg)})
        self._decls.append(
            self.session.declare_queryable(keys.config, lambda q: q.reply(keys.config, served))
        )
        # The world's done, once it came, for a node restarted as the run ended (the world may
        # be gone by then): it sees the run is over and ends.
        self._decls.append(
            self.session.declare_queryable(keys.done, lambda q: answer_done(done(), keys.done, q))
        )

    @property
    def connect(self) -> str:
        """The endpoint the run's own nodes connect to."""
        return self.local or self.endpoint

    def close(self) -> None:
        """Undeclare everything, close the session and remove the run's credentials.

        The credentials and the certificates made for the run go whatever else fails.
        """
        try:
            for decl in self._decls:
                try:
                    decl.undeclare()
                except Exception as exc:  # noqa: BLE001 - a session already closed: nothing to undo
                    log.debug("undeclaring %r: %s", decl, exc)
            self._decls = []
            if self.session is not None:
                session, self.session = self.session, None
                session.close()
        finally:
            if self.auth is not None:
                self.auth.remove()
            if self._made is not None:
                shutil.rmtree(self._made, ignore_errors=True)


def answer_done(done: dict | None, key: str, query: zenoh.Query) -> None:
    """Reply with the run's done message once there is one."""
    if done is not None:
        query.reply(key, encode(done))
