"""The node entry point maps errors to exit codes: usage 2 (one line), a bug 1 (traceback logged)."""

import logging
import subprocess
import sys

import pytest

from agents import __main__ as entry
from agents import leader


def node(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "agents", *args], capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize(
    "args, says",
    [
        (["controller", "--run", "r", "--robot", "x1"], "controller needs --robot"),
        (["controller", "--run", "r", "--robot", "f1,f1"], "names a follower twice"),
        (["leader", "--run", "a/b"], "run id must be"),
        (["leader", "--run", "r", "--set", "mpc.horizon=0"], "mpc.horizon"),
        (["camera", "--run", "r", "--connect", "tcp/127.0.0.1:1"], "cannot connect"),
    ],
)
def test_usage_errors_exit_2_with_one_line(args, says):
    if "--connect" not in args:
        args = [*args, "--connect", "tcp/127.0.0.1:1"]
    out = node(*args)
    assert out.returncode == 2, out.stderr
    errors = [line for line in out.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and says in errors[0], out.stderr
    assert "Traceback" not in out.stderr


def test_a_bug_in_a_node_is_a_crash_with_its_traceback_in_the_log(monkeypatch, caplog):
    def broken(ctx):
        raise ZeroDivisionError("a bug, not bad usage")

    monkeypatch.setattr(leader, "main", broken)
    with caplog.at_level(logging.ERROR, logger="agents"):
        code = entry.run_node("leader", "r", None, None, "tcp/127.0.0.1:1", [])
    assert code == 1
    (record,) = [r for r in caplog.records if r.name == "agents"]
    assert "crashed" in record.getMessage() and record.exc_info[0] is ZeroDivisionError


def test_a_value_error_from_a_bug_is_not_bad_usage(monkeypatch):
    def broken(ctx):
        raise ValueError("an internal check failed")

    monkeypatch.setattr(leader, "main", broken)
    assert entry.run_node("leader", "r", None, None, "tcp/127.0.0.1:1", []) == 1


def test_a_node_connecting_before_the_runs_config_is_served_is_still_checked():
    """The launcher declares its config queryable just after its router opens; a node in between
    must ask again, not go on unchecked."""
    import threading

    from agents.common import NodeContext
    from platoon.config import config_hash, load_config
    from platoon.errors import UsageError
    from platoon.io.bus import free_port, open_router
    from platoon.io.messages import Keys, encode

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys("late")
    run_cfg = load_config(None, [])
    served = encode({"config": run_cfg.to_dict(), "hash": config_hash(run_cfg)})
    router = open_router(endpoint)
    declared = threading.Event()

    def declare_late() -> None:
        declared.wait(0.5)  # after the node has asked once and found no one
        router.declare_queryable(keys.config, lambda q: q.reply(keys.config, served))

    late = threading.Thread(target=declare_late)
    late.start()
    try:
        ctx = NodeContext(cfg=load_config(None, ["mpc.horizon=1"]), run="late", endpoint=endpoint)
        with pytest.raises(UsageError, match="mpc.horizon"):
            ctx.bus("leader")
    finally:
        late.join()
        router.close()
