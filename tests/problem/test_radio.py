"""The radio's link model (issue 27, first part): arrival ticks, loss, bursts, range, seeds."""

import itertools
import math

import pytest

from platoon.problem.radio import Link, LinkState, arrival_tick

TS = 0.11


def test_a_plan_never_arrives_in_the_tick_it_was_made_and_latency_rounds_up_to_a_tick():
    assert arrival_tick(5, 0.0, TS) == 6  # no latency: the next tick, never the same one
    assert arrival_tick(5, 0.05, TS) == 6
    assert arrival_tick(5, 0.11, TS) == 6  # exactly one period (to within rounding)
    assert arrival_tick(5, 0.12, TS) == 7
    assert arrival_tick(5, 0.2, TS) == 7 and arrival_tick(5, 0.22, TS) == 7 and arrival_tick(5, 0.23, TS) == 8


def test_a_link_is_seeded_per_pair_and_loses_about_its_share():
    link = Link(loss=0.3)
    s = LinkState(link, 4, 1, 2)
    a = [s.send(k, 0.2, TS) for k in range(2000)]
    s = LinkState(link, 4, 1, 2)
    b = [s.send(k, 0.2, TS) for k in range(2000)]
    other = LinkState(link, 4, 0, 2)
    c = [other.send(k, 0.2, TS) for k in range(2000)]
    assert a == b and a != c  # the same seed and pair, the same fate; another pair, another
    lost = sum(x is None for x in a) / len(a)
    # binomial(2000, 0.3): sigma about 1 %; 5 sigma either way
    assert 0.25 < lost < 0.35
    assert all(x == k + 1 for k, x in enumerate(a) if x is not None)


def test_bursts_lose_burst_len_in_a_row_and_range_cuts_the_link():
    s = LinkState(Link(burst=0.05, burst_len=7), 1, 0, 1)
    fate = [s.send(k, 0.1, TS) is None for k in range(4000)]
    runs = [len(list(group)) for lost, group in itertools.groupby(fate) if lost]
    # bursts may follow one another at once, so a run is a whole number of bursts
    assert runs and all(r % 7 == 0 for r in runs)
    far = LinkState(Link(range=0.5), 1, 0, 1)
    assert far.send(0, 0.49, TS) == 1 and far.send(1, 0.51, TS) is None


@pytest.mark.parametrize(
    "kwargs",
    [
        {"latency": -0.1},
        {"latency": math.inf},
        {"loss": 1.0},
        {"burst": -0.1},
        {"burst_len": 0},
        {"range": 0.0},
    ],
)
def test_bad_link_values_are_refused(kwargs):
    with pytest.raises(ValueError):
        Link(**kwargs)


def test_topologies_say_who_hears_whom_and_a_robots_own_list_comes_first():
    from platoon.problem.radio import listening, senders

    names = ["leader", "f1", "f2", "f3"]
    assert listening("camera", names, {}) == {}
    assert listening("predecessor", names, {}) == {"f1": ("leader",), "f2": ("f1",), "f3": ("f2",)}
    plf = listening("predecessor_leader", names, {})
    assert plf == {"f1": ("leader",), "f2": ("f1", "leader"), "f3": ("f2", "leader")}
    own = listening("camera", names, {"f3": ("f1", "leader", "f3")})
    assert own == {"f3": ("f1", "leader")}  # never itself; no one else hears anyone
    assert senders(own, names) == ["leader", "f1"]


def _plan(robot, tick):
    return {"robot": robot, "tick": tick, "t": round(tick * TS, 9), "plan": [[float(tick), 0.0, 0.0]]}


def test_the_radio_delivers_a_tick_later_at_the_earliest_and_a_listener_more_changes_no_other_link():
    from platoon.problem.radio import Radio

    names = ["leader", "f1", "f2"]
    links = {("leader", "f1"): Link(loss=0.3), ("f1", "f2"): Link(latency=0.2)}

    def run(links):
        radio, got = Radio(links, names, 3, TS), []
        for k in range(200):
            got.append(radio.deliver(k))
            for s in ("leader", "f1"):
                radio.send(_plan(s, k))
        return got

    got = run(links)
    f2 = [[p["tick"] for p in d.get("f2", [])] for d in got]
    assert f2[:4] == [[], [], [0], [1]]  # 0.2 s: two ticks of 0.11 s
    f1 = [d.get("f1", []) for d in got]
    share = sum(not d for d in f1[1:]) / 199
    assert 0.2 < share < 0.4  # about the link's loss
    assert all(p["tick"] == k - 1 for k, d in enumerate(f1) for p in d)  # latency 0: the next tick
    more = run({**links, ("leader", "f2"): Link(loss=0.5)})
    assert [d.get("f1", []) for d in more] == f1  # the leader's link to f1 draws as before


def test_a_plan_book_keeps_the_newest_of_each_sender_and_bad_plans_are_refused():
    from platoon.problem.radio import PlanBook, parse_plan

    book = PlanBook()
    book.take([_plan("f1", 5), _plan("leader", 3)])
    book.take([_plan("f1", 4)])  # late and older: not taken
    assert {r: p["tick"] for r, p in book.held().items()} == {"f1": 5, "leader": 3}
    assert parse_plan(_plan("f1", 1))
    for bad in (
        {**_plan("f1", 1), "plan": [[math.nan, 0.0]]},
        {**_plan("f1", 1), "plan": []},
        {**_plan("f1", 1), "plan": [[1.0]]},
        {**_plan("f1", 1), "tick": True},
        {"robot": "f1"},
        None,
    ):
        assert not parse_plan(bad)
