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
