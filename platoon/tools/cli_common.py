"""What every ``platoon`` command shares: the typer app, the consoles and the one-line errors."""

from __future__ import annotations

import socket
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

import typer
from rich.console import Console
from rich.progress import Progress, TaskID

if TYPE_CHECKING:
    from platoon.io.recording import Recording

app = typer.Typer(
    add_completion=False,
    # Help texts are plain: "[s]", "[rad/s]" are units, not rich markup to be swallowed.
    rich_markup_mode=None,
    no_args_is_help=True,
    help="Two-wheeled robots in a platoon, steered by an exact hybrid MPC.",
)
console = Console()
err = Console(stderr=True)


def interrupt(signum: int, frame: object) -> None:
    """A signal handler that turns SIGTERM into the KeyboardInterrupt a run shuts down on."""
    raise KeyboardInterrupt


def completed(prog: Progress, task: TaskID, t: float) -> None:
    """Progress callback: ``task`` has reached ``t``."""
    prog.update(task, completed=t)


def fail(message: str, code: int = 2) -> NoReturn:
    """Print ``error: message`` on stderr and exit with ``code`` (2: bad usage)."""
    err.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def read_or_fail(path: Path) -> Recording:
    """Read a recording for a command: exit 2 with one line if unreadable, warn if cut short."""
    from platoon.io.recording import RecordingError, read_recording

    try:
        rec = read_recording(path)
    except RecordingError as exc:
        fail(str(exc))
    if rec.truncated:
        err.print(
            f"[yellow]warning:[/] {path} is truncated (no footer); reading what is there", highlight=False
        )
    if not rec.messages:
        fail(f"{path}: no messages in the recording")
    return rec


def check_listen_address(flag: str, address: str) -> None:
    """Exit 2 with one line unless ``address`` (HOST:PORT) can be listened on here, now."""
    from platoon.io.live import parse_address

    try:
        host, port = parse_address(address)
    except ValueError as exc:
        fail(f"{flag}: {exc}")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
        with socket.socket(infos[0][0], socket.SOCK_STREAM) as probe:
            probe.bind(infos[0][4])
    except OSError as exc:
        fail(f"{flag}: cannot listen on {host}:{port}: {exc.strerror or exc}")
