"""Message schemas: what ``parse`` lets through and what it drops."""

import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from platoon.io.messages import MAX_PAYLOAD, SCHEMAS, Keys, conforms, encode, parse, schema_for_key

POSE = {"t": 1.5, "x": 0.25, "y": -0.5, "theta": 3.0, "robot": "f1"}


def _reference(msg, schema) -> bool:
    """The schema read literally, one JSON-schema keyword at a time (the oracle)."""
    for key in schema.get("required", []):
        if key not in msg:
            return False
    for key, prop in schema.get("properties", {}).items():
        if key not in msg or "type" not in prop:
            continue
        kinds = prop["type"] if isinstance(prop["type"], list) else [prop["type"]]
        v = msg[key]
        ok = False
        for kind in kinds:
            if kind == "number":
                ok |= isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            elif kind == "integer":
                ok |= isinstance(v, int) and not isinstance(v, bool)
            elif kind == "boolean":
                ok |= isinstance(v, bool)
            elif kind == "string":
                ok |= isinstance(v, str)
            elif kind == "array":
                ok |= isinstance(v, list)
            elif kind == "object":
                ok |= isinstance(v, dict)
            elif kind == "null":
                ok |= v is None
        if not ok:
            return False
    return True


def test_a_good_pose_parses_to_itself():
    assert parse(encode(POSE), "pose") == POSE


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf"), True, "1.0", None, [1.0]])
def test_a_pose_with_a_bad_number_is_dropped(bad):
    msg = dict(POSE, x=bad)
    assert parse(json.dumps(msg).encode(), "pose") is None


@pytest.mark.parametrize("key", ["t", "x", "y", "theta"])
def test_a_pose_missing_a_required_field_is_dropped(key):
    msg = {k: v for k, v in POSE.items() if k != key}
    assert parse(encode(msg), "pose") is None


@pytest.mark.parametrize("payload", [b"", b"not json", b"[1, 2]", b'"x"', b"{", b"\xff\xfe"])
def test_what_is_not_a_json_object_is_dropped(payload):
    assert parse(payload, "pose") is None


def test_an_oversized_payload_is_dropped_before_decoding():
    msg = dict(POSE, pad="x" * MAX_PAYLOAD)
    assert parse(json.dumps(msg).encode(), "pose") is None


def test_integers_are_numbers_and_extra_fields_are_kept():
    msg = dict(POSE, t=2, extra={"a": 1})
    assert parse(encode(msg), "pose") == msg


def test_a_schema_built_at_run_time_is_checked_by_its_own_rules():
    # The checks are cached per schema object: each new schema is read by its own rules.
    for kind, good, bad in [("string", "a", 1), ("integer", 3, 3.5), ("boolean", False, 0)]:
        schema = {"required": ["v"], "properties": {"v": {"type": kind}}}
        assert conforms({"v": good}, schema) and not conforms({"v": bad}, schema)
        del schema


values = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-10, 10),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=3),
    st.lists(st.integers(), max_size=2),
    st.dictionaries(st.text(max_size=2), st.integers(), max_size=1),
)


_GOOD = {
    "number": st.floats(-5, 5),
    "integer": st.integers(0, 9),
    "boolean": st.booleans(),
    "string": st.text(max_size=3),
    "array": st.lists(st.integers(), max_size=2),
    "object": st.just({}),
    "null": st.none(),
}
_ABSENT = object()


@settings(max_examples=400, deadline=None)
@given(schema=st.sampled_from(sorted(SCHEMAS)), data=st.data())
def test_parse_agrees_with_the_schema_read_literally(schema, data):
    # Mostly good fields, so that one bad or missing field decides: that is where a check can err.
    msg = {}
    for key, prop in SCHEMAS[schema].get("properties", {}).items():
        kinds = prop.get("type", "null")
        kinds = kinds if isinstance(kinds, list) else [kinds]
        good = st.one_of(*[_GOOD[k] for k in kinds])
        v = data.draw(st.one_of(good, good, good, values, st.just(_ABSENT)))
        if v is not _ABSENT:
            msg[key] = v
    assert conforms(msg, SCHEMAS[schema]) == _reference(msg, SCHEMAS[schema])
    assert (parse(json.dumps(msg).encode(), schema) is not None) == _reference(
        json.loads(json.dumps(msg)), SCHEMAS[schema]
    )


def test_poses_reads_what_split_then_parse_read():
    """The nodes' one decode of a poses message: the same poses and verdicts as split + parse."""
    from platoon.io.messages import poses, poses_payload, split

    good = encode({"t": 0.1, "x": 0.5, "y": 0.3, "theta": 0.0, "robot": "f1"})
    nan = b'{"robot":"leader","t":0.1,"theta":0.0,"x":NaN,"y":0.3}'
    wrong = json.dumps({"robot": "f2", "t": 0.1, "x": "a", "y": 0.3, "theta": 0.0}, sort_keys=True).encode()
    nameless = encode({"t": 0.1, "x": 0.5, "y": 0.3, "theta": 0.0})
    for batch in ([good], [good, wrong], [nan, good], [good, nameless, wrong], []):
        payload = poses_payload(0.1, batch)
        assert poses(payload) == [(r, parse(p, "pose")) for r, _, p in split(payload)], batch
    assert [m is None for _, m in poses(poses_payload(0.1, [nan, good, wrong]))] == [True, False, True]
    assert poses(b"\x00garbage") is None and split(b"\x00garbage") is None


def test_the_radio_and_plan_keys_have_their_schemas():
    k = Keys("r")
    assert schema_for_key(k.plan("f3")) == "plan" and schema_for_key(k.radio_ready) == "radio_ready"
    assert schema_for_key(k.topology) == "topology"


def test_the_fast_pose_check_agrees_with_the_schema():
    """poses() checks a pose without walking the schema; it says what conforms() says, value by value."""
    import itertools

    from platoon.io.messages import SCHEMAS, _is_pose, conforms

    values = [0.5, 1, 0, -3, True, False, None, "1", math.nan, math.inf, -math.inf, 1e308, [1], {}]
    for value, extra in itertools.product(values, repeat=2):
        for key in ("t", "x", "y", "theta"):
            p = {"t": 0.1, "x": 0.2, "y": 0.3, "theta": 0.4, "robot": "f1", key: value, "other": extra}
            assert _is_pose(p) == conforms(p, SCHEMAS["pose"]), p
    missing = {"t": 0.1, "x": 0.2, "y": 0.3, "robot": "f1"}
    assert not _is_pose(missing) and not conforms(missing, SCHEMAS["pose"])
