"""The Zenoh plumbing on a real loopback router."""

import time

from platoon.io.bus import ZenohBus, free_port, open_router
from platoon.io.messages import Keys


def test_inbox_waits_on_several_keys_with_a_timeout(connect_when_up):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(endpoint)
    keys = Keys("inbox")
    node = ZenohBus(endpoint, "test", keys)
    other = connect_when_up(endpoint)
    try:
        box = node.inbox(keys.cmd("*"), keys.stop)
        t0 = time.monotonic()
        assert box.get(0.2) is None  # nothing: returns after the timeout, not before
        waited = time.monotonic() - t0
        assert 0.19 <= waited < 1.0
        assert box.try_get() is None
        time.sleep(0.3)  # subscriptions reach the publisher's session
        other.put(keys.cmd("f1"), b"one")
        other.put(keys.stop, b"two")
        other.put(keys.clock, b"not subscribed")
        got = [box.get(2.0), box.get(2.0)]
        # Each subscription's callback runs on a thread of its own (zenoh-python), so the order
        # between keys is not kept: the Inbox promises every sample, not their interleaving.
        assert sorted(got) == [(keys.cmd("f1"), b"one"), (keys.stop, b"two")]
        assert box.get(0.1) is None
    finally:
        other.close()
        node.close()
        router.close()


def test_a_node_waits_a_moment_for_its_router():
    """A node started a little before the router still connects (a hand-started node, another host)."""
    import threading

    from platoon.errors import UsageError

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    got = {}

    def connect():
        got["bus"] = ZenohBus(endpoint, "early", Keys("early"), connect_timeout=5.0)

    t = threading.Thread(target=connect)
    t.start()
    time.sleep(0.8)  # the node is trying already
    router = open_router(endpoint)
    try:
        t.join(timeout=10)
        assert "bus" in got
        got["bus"].close()
    finally:
        router.close()
    t0 = time.monotonic()
    try:
        ZenohBus(f"tcp/127.0.0.1:{free_port()}", "late", Keys("late"), connect_timeout=0.5)
    except UsageError as exc:
        assert "cannot connect" in str(exc) and 0.5 <= time.monotonic() - t0 < 3
    else:
        raise AssertionError("connected to nothing")
