"""What every ``platoon`` command shares: the typer app, the consoles and the one-line errors."""

from __future__ import annotations

import socket
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import Progress, TaskID
from rich.table import Table
from rich.text import Text

from platoon.config import Config, ConfigError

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
    # The message is text, not markup: "[sweep]" or "[m]" in it must show as written.
    err.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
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


def check_plugins(cfg: Config) -> Config:
    """The run's controller kind and leader path build (``control.registry.check_plugins``), or exit 2."""
    from platoon.control.registry import check_plugins as check

    try:
        check(cfg)
    except ConfigError as exc:
        fail(str(exc))
    return cfg


def check_listen_address(flag: str, address: str) -> None:
    """Exit 2 with one line unless ``address`` (HOST:PORT) can be listened on here, now."""
    from platoon.io.transport import parse_address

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


def fitted_tables(
    title: str, columns: list[str], rows: list[list[str]], *, keys: int = 1, width: int | None = None
) -> list[Table]:
    """The rows as one table if it fits ``width`` (the terminal's), else as several side tables.

    Headers wrap at their spaces (so a unit goes under its name); when even then the table is
    wider than the terminal, the columns after the first ``keys`` are packed, in order, into as
    few tables as fit, each repeating the key columns.  Nothing is ever cut.
    """
    width = console.width if width is None else width

    def cells(i: int) -> int:
        return max((len(r[i]) for r in rows), default=0)

    def need(i: int, wrapped: bool) -> int:  # content width: header (or its longest word), cells
        head = max((len(w) for w in columns[i].split()), default=0) if wrapped else len(columns[i])
        return max(head, cells(i))

    wrapped = 1 + sum(need(i, False) + 3 for i in range(len(columns))) > width
    key_w = 1 + sum(need(i, wrapped) + 3 for i in range(keys))
    groups: list[list[int]] = [[]]
    used = key_w
    for i in range(keys, len(columns)):
        if groups[-1] and used + need(i, wrapped) + 3 > width:
            groups.append([])
            used = key_w
        groups[-1].append(i)
        used += need(i, wrapped) + 3
    tables = []
    for n, group in enumerate(groups):
        name = title if len(groups) == 1 else f"{title} ({n + 1}/{len(groups)})"
        table = Table(title=Text(name))
        for i in [*range(keys), *group]:
            # Text, not markup: "[m]" is a unit, which rich would swallow as a tag.  Widths are
            # fixed where headers wrap, so that a header breaks at its spaces, never in a word.
            table.add_column(Text(columns[i]), justify="right", width=need(i, True) if wrapped else None)
        for r in rows:
            table.add_row(*(Text(r[i]) for i in [*range(keys), *group]))
        tables.append(table)
    return tables


def print_tables(title: str, columns: list[str], rows: list[list[str]], *, keys: int = 1) -> None:
    """Print :func:`fitted_tables` on the console."""
    for table in fitted_tables(title, columns, rows, keys=keys):
        console.print(table)


def check_folder(flag: str, path: Path) -> None:
    """Exit 2 with one line unless ``path`` is, or can be made, a folder that takes files."""
    if path.exists() and not path.is_dir():
        fail(f"{flag}: {path} is a file, not a folder")
    check_writable(flag, path / "probe")


def check_writable(flag: str, path: Path) -> None:
    """Exit 2 with one line unless a file can be written at ``path`` (checked before any work).

    Missing folders are fine when they can be made: the nearest existing one must take a file.
    Nothing is left behind by the check.
    """
    if path.is_dir():
        fail(f"{flag}: {path} is a folder, not a file")
    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        fail(f"{flag}: cannot write {path}: {folder} is not a folder")
    try:
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".platoon-probe-"):
            pass
    except OSError as exc:
        fail(f"{flag}: cannot write {path}: {exc.strerror or exc}")
