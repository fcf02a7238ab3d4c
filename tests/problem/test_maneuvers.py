"""Maneuvers (issue 27): the schedule of who follows whom, and the [[events]] a config may hold."""

import subprocess
import sys
from pathlib import Path

import pytest

from platoon.config import ConfigError, config_from_dict, load_config
from platoon.problem.maneuvers import Schedule, events_from

TS = 0.11
EVENTS = (
    'events=[{kind="leave",robot="f3",at=8.0,x=1.6,y=0.95},{kind="join",robot="f6",at=14.0},'
    '{kind="join",robot="f7",at=20.0,after="f1",open=4.0}]'
)


def test_the_schedule_takes_a_leaver_out_puts_joiners_in_and_opens_a_gap_first():
    names = ["leader", *(f"f{k}" for k in range(1, 8))]
    s = Schedule(
        names, events_from(load_config(None, ["platoon.followers=7", EVENTS]).to_dict()["events"], "t"), TS
    )
    assert s.chain(0) == ("leader", "f1", "f2", "f3", "f4", "f5")  # the joiners stand parked
    assert s.changes() == [0, 73, 128, 219]  # 8.03 s, 14.08 s, 24.09 s: the first tick at or after each
    assert s.chain(73) == ("leader", "f1", "f2", "f4", "f5") and s.predecessor("f4", 72) == "f3"
    assert s.predecessor("f4", 73) == "f2" and s.predecessor("f3", 73) is None
    assert s.chain(128)[-1] == "f6" and s.predecessor("f6", 127) is None
    assert s.chain(219) == ("leader", "f1", "f7", "f2", "f4", "f5", "f6")
    assert [s.role("f3", k) for k in (72, 73)] == ["chain", "leaving"]
    assert [s.role("f7", k) for k in (0, 218, 219)] == ["parked", "parked", "chain"]
    # f2 opens the gap from 20 s (tick 182), ramped over three quarters of the 4 s, until f7 is in.
    ramp = [s.opening("f2", k) for k in (181, 182, 200, 209, 218, 219)]
    assert ramp[0] == 0 and 0 < ramp[1] < ramp[2] < 1 and ramp[3] == ramp[4] == 1 and ramp[5] == 0
    assert s.situation("f2", 200) == ("f1", {"opening": ramp[2], "place": 2})
    assert s.situation("f3", 100) == ("f3", {"role": "leaving", "park": [1.6, 0.95]})
    assert s.situation("f7", 0) == ("f7", {"role": "parked"})
    # The chain the world announced is the one a follower takes, whatever its own schedule says.
    assert s.situation("f4", 80, ("leader", "f4")) == ("leader", {"place": 1})


def test_events_round_trip_through_the_recorded_config_and_a_run_without_any_has_no_key():
    cfg = load_config(None, ["platoon.followers=7", EVENTS])
    assert config_from_dict(cfg.to_dict()).events == cfg.events
    assert "events" not in load_config(None).to_dict()
    shipped = load_config("maneuvers")
    assert shipped.mpc.avoid == "all" and [e.kind for e in shipped.events] == ["leave", "join", "join"]


@pytest.mark.parametrize(
    ("events", "says"),
    [
        ('[{kind="leave",robot="f3",at=8.0}]', "a leave needs x and y"),
        ('[{kind="jump",robot="f3",at=8.0}]', 'kind = "leave" or "join"'),
        ('[{kind="join",robot="f9",at=1.0}]', "'f9' is not a follower of this run"),
        (
            '[{kind="join",robot="f3",at=1.0},{kind="join",robot="f3",at=2.0}]',
            "f3 is in the chain already",
        ),
        ('[{kind="join",robot="f4",at=1.0,after="f9"}]', "after: 'f9' is not in the chain at 5 s"),
        (
            '[{kind="leave",robot="f1",at=1.0,x=0,y=0},{kind="leave",robot="f1",at=2.0,x=0,y=0}]',
            "f1 is not in the chain then",
        ),
        ('[{kind="join",robot="f4",at=-1.0}]', "expected a time >= 0 s"),
        ('[{kind="join",robot="f4",at=1.0,x=3}]', "unknown key 'x'"),
    ],
)
def test_a_bad_event_is_one_line_naming_it(events, says):
    with pytest.raises(ConfigError, match=None) as err:
        load_config(None, ["platoon.followers=4", f"events={events}"])
    assert says in str(err.value) and "\n" not in str(err.value)


def test_a_robot_that_left_may_join_again():
    cfg = load_config(
        None,
        [
            "platoon.followers=3",
            'events=[{kind="leave",robot="f2",at=1.0,x=0.1,y=0.1},{kind="join",robot="f2",at=5.0}]',
        ],
    )
    s = cfg.schedule()
    assert s.chain(0) == ("leader", "f1", "f2", "f3") and s.chain(20)[-1] == "f3"
    assert s.chain(50) == ("leader", "f1", "f3", "f2")


def test_a_join_behind_a_robot_that_leaves_before_the_join_takes_effect_is_refused_in_one_line(tmp_path):
    # Issue 35, item 1: f7 joins after f1 at 10 s (in at 14 s), f1 leaves at 12 s.  It was a
    # ValueError ("'f1' is not in list") with a traceback from Schedule; now one line naming the event.
    events = (
        'events=[{kind="join",robot="f7",at=10.0,after="f1",open=4.0},'
        '{kind="leave",robot="f1",at=12.0,x=1.0,y=0.1}]'
    )
    with pytest.raises(ConfigError) as err:
        load_config("maneuvers", [events])
    assert "events[0] (join f7 at 10 s): after: 'f1' is not in the chain at 14 s" in str(err.value)
    assert "\n" not in str(err.value)
    # And from the command line: exit 2, that one line, no traceback.
    out = subprocess.run(
        [
            str(Path(sys.executable).with_name("platoon")),
            "run",
            "maneuvers",
            "--set",
            events,
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert (
        "after: 'f1' is not in the chain at 14 s" in out.stderr and len(out.stderr.strip().splitlines()) == 1
    )


def test_the_robot_behind_a_joiners_place_may_not_change_while_it_opens_the_gap():
    events = (
        'events=[{kind="join",robot="f7",at=10.0,after="f1",open=4.0},'
        '{kind="leave",robot="f2",at=12.0,x=1.0,y=0.1}]'
    )
    with pytest.raises(ConfigError, match="the chain behind f1 changes while the gap opens"):
        load_config("maneuvers", [events])


def test_a_robot_that_leaves_rejoins_and_leaves_again_drives_out_after_each_leave():
    # Issue 35, item 2: the schedule kept only the last leave, so between the first leave and
    # the rejoin the robot was "parked", standing in the lane where it had left the chain.
    cfg = load_config(
        None,
        [
            "platoon.followers=3",
            'events=[{kind="leave",robot="f2",at=1.1,x=0.1,y=0.1},{kind="join",robot="f2",at=5.5},'
            '{kind="leave",robot="f2",at=11.0,x=0.2,y=0.9}]',
        ],
    )
    s = cfg.schedule()
    assert [s.role("f2", k) for k in (9, 10, 30, 49, 50, 99, 100, 150)] == [
        "chain",
        "leaving",
        "leaving",
        "leaving",
        "chain",
        "chain",
        "leaving",
        "leaving",
    ]
    assert s.situation("f2", 30) == ("f2", {"role": "leaving", "park": [0.1, 0.1]})
    assert s.situation("f2", 120) == ("f2", {"role": "leaving", "park": [0.2, 0.9]})
    assert s.predecessor("f3", 30) == "f1" and s.predecessor("f2", 60) == "f3"


def test_with_maneuvers_a_follower_hears_whom_it_follows_in_any_chain_in_force():
    cfg = load_config("maneuvers", ["platoon.topology=predecessor"])
    hears = cfg.listening()
    assert hears["f4"] == ("f3", "f2") and hears["f2"] == ("f1", "f7") and hears["f7"] == ("f1",)
    assert hears["f6"] == ("f5",) and "f3" in hears  # f3 heard f2 while it was in the chain
    s = cfg.schedule()
    assert s.situation("f2", 300) == ("f7", {"place": 3}) and s.situation("f4", 80) == ("f2", {"place": 3})
