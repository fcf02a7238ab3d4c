"""A recording's file written by a process of its own: the run's messages piped to it as they come.

The one-process engine runs every node on one core; the file's work (the messages split and
decoded, the Foxglove scene derived from them, zstd, the MCAP records) is most of what its
recorder does.  Given to a :class:`WriterProcess`, that work goes to a child process on another
core while the run goes on: the child runs the same :class:`~platoon.io.recording.Recorder` on
the same messages in the same order, so the file's bytes are those the recorder would have
written itself.  The child also holds the run, as the recorder would have, and once it has seen
the run's end writes its summary (:attr:`platoon.runtime.paths.RunPaths.summary`), as the
processes engine's recorder does with ``--summary``.

The child reads frames from its standard input until an end frame or the end of the pipe (its
parent gone, even killed: what came is written and the file finished); it runs in a session of
its own, so a Ctrl-C meant for the run does not cut the file short.
"""

from __future__ import annotations

import json
import logging
import os
import struct
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import IO, Any, BinaryIO

from platoon.analysis.metrics import write_summary
from platoon.errors import RecordingError
from platoon.io.messages import decode
from platoon.io.recording import Recorder, Recording
from platoon.io.scene import SceneBuilder
from platoon.runtime.paths import RunPaths
from platoon.runtime.processes import own_code

__all__ = ["WriterProcess", "main", "summarize"]

log = logging.getLogger("agents.writer")

#: A frame: its kind, then the lengths of its two parts (a message: key and payload).
_FRAME = struct.Struct("<BII")
_START, _MESSAGE, _METADATA, _END = 0, 1, 2, 3
#: Bytes the parent gathers before it hands them to the pipe (and the pipe's own buffer).
_BUFFER = 1 << 20
#: Seconds the parent waits for the child to finish the file once the run has ended.
FINISH_TIMEOUT = 60.0


class WriterProcess:
    """The parent's end: what a :class:`~platoon.io.recording.Recorder` writes, sent to the child.

    Parameters
    ----------
    path : Path
        The MCAP file the child writes.
    config : dict
        The run's config (nested sections): the child's scene is made from it.
    chunk_size : int
        Bytes of messages per MCAP chunk (the recorder's).
    order, hold
        The order the recorder writes its messages in (:class:`~platoon.io.recording.Recorder`).
    """

    def __init__(
        self,
        path: Path,
        config: dict[str, Any],
        chunk_size: int,
        *,
        order: dict[str, int] | None = None,
        hold: float = 0.0,
    ) -> None:
        self.path = Path(path)
        self._err = tempfile.TemporaryFile()
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "agents.writer"],
            env=own_code(),  # this platoon's writer, whatever folder the run is started from
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            stderr=self._err,
            start_new_session=True,
            bufsize=_BUFFER,
        )
        assert self._proc.stdin is not None
        _widen(self._proc.stdin)
        self._out: IO[bytes] | None = self._proc.stdin
        start = {
            "path": str(self.path),
            "config": config,
            "chunk_size": chunk_size,
            "order": order,
            "hold": hold,
        }
        self._frame(_START, json.dumps(start).encode(), b"")

    def write(self, key: str, payload: bytes) -> None:
        """One message of ``key``, as received."""
        self._frame(_MESSAGE, key.encode(), payload)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """One metadata record."""
        self._frame(_METADATA, name.encode(), json.dumps(data).encode())

    def flush(self) -> None:
        """Hand what is gathered to the child (the recorder has nothing else to do)."""
        if self._out is not None:
            try:
                self._out.flush()
            except BrokenPipeError:
                self._failed()

    def finish(self) -> None:
        """The end frame; then wait for the child to finish the file (RecordingError if it failed)."""
        if self._out is None:
            return
        out, self._out = self._out, None
        try:
            out.write(_FRAME.pack(_END, 0, 0))
            out.close()
        except BrokenPipeError:
            pass  # the child is gone: its exit status says why
        try:
            code = self._proc.wait(FINISH_TIMEOUT)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
            raise RecordingError(
                f"{self.path}: its writer did not finish within {FINISH_TIMEOUT:g} s"
            ) from None
        if code != 0:
            self._failed()

    def _frame(self, kind: int, first: bytes, second: bytes) -> None:
        if self._out is None:
            raise RecordingError(f"{self.path}: written to after it was finished")
        try:
            self._out.write(_FRAME.pack(kind, len(first), len(second)))
            self._out.write(first)
            self._out.write(second)
        except BrokenPipeError:
            self._failed()

    def _failed(self) -> None:
        """The child ended before its time: RecordingError with the last line it wrote."""
        self._out = None
        code = self._proc.wait()
        self._err.seek(0)
        lines = self._err.read().decode(errors="replace").strip().splitlines()
        why = lines[-1] if lines else "no message"
        raise RecordingError(f"{self.path}: its writer process ended with exit {code}: {why}")


def summarize(held: Recording, where: Path) -> None:
    """The run's summary into ``where`` (:func:`platoon.analysis.metrics.write_summary`); never fails.

    None for a run that has not ended, nor for one Ctrl-C or SIGTERM stopped (its command prints
    no table: nothing to hold its end up for).
    """
    done = held.topic("world/done")
    if not done or done[-1].get("reason") == "stopped: interrupted":
        return
    try:
        where.parent.mkdir(parents=True, exist_ok=True)
        if not write_summary(held, where):
            log.info("the run's summary does not go into JSON as it is: its reader computes it")
    except Exception:  # the recording is finished: a summary not written is computed by its reader
        log.exception("the run's summary was not written")


def _widen(pipe: IO[bytes]) -> None:
    """The pipe's buffer as large as the system lets it be (Linux; elsewhere as it is: fcntl is Unix's).

    A pipe holds 64 KiB: a few ticks of a long chain's messages would wait for the child to work
    through them, and the run with them.  With a megabyte the run hands over a batch and goes on.
    """
    import fcntl

    setpipe = getattr(fcntl, "F_SETPIPE_SZ", None)
    if setpipe is None:
        return
    try:
        most = int(Path("/proc/sys/fs/pipe-max-size").read_text())
        fcntl.fcntl(pipe.fileno(), setpipe, min(most, _BUFFER))
    except (OSError, ValueError):
        pass  # the system's own size: slower, not wrong


def _read(src: BinaryIO) -> tuple[int, bytes, bytes] | None:
    """The next frame (None: the end of the pipe, or a frame cut short by it)."""
    head = src.read(_FRAME.size)
    if len(head) < _FRAME.size:
        return None
    kind, n, m = _FRAME.unpack(head)
    body = src.read(n + m)
    if len(body) < n + m:
        return None
    return kind, body[:n], body[n:]


def main(src: BinaryIO | None = None) -> int:
    """The child: frames from ``src`` (standard input) into the file its start frame names."""
    src = src if src is not None else sys.stdin.buffer
    first = _read(src)
    if first is None or first[0] != _START:
        print("error: no start frame", file=sys.stderr)
        return 2
    start = json.loads(first[1])
    path = Path(start["path"])
    held = Recording(path)
    scene = SceneBuilder.for_config(start["config"])
    rec = Recorder(
        path, scene=scene, chunk_size=start["chunk_size"], keep=held, order=start["order"], hold=start["hold"]
    )
    ended = False
    try:
        while (frame := _read(src)) is not None:
            if frame[0] == _END:
                ended = True
                break
            kind, first_part, second = frame
            if kind == _MESSAGE:
                try:
                    msg = decode(second)
                except ValueError:
                    msg = None
                rec.write(first_part.decode(), second, msg)
            elif kind == _METADATA:
                rec.add_metadata(first_part.decode(), json.loads(second))
    finally:
        rec.finish()
    if ended:  # the whole run came: its summary
        summarize(held, RunPaths(path).summary)
    return 0


if __name__ == "__main__":
    code = main()
    # Its file and summary are written: the interpreter's own teardown (freeing the run it held,
    # a tenth of a second at K = 10, 60 s) is not waited for by the run that waits for it.
    sys.stderr.flush()
    os._exit(code)
