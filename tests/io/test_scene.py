"""The derived Foxglove channels, from messages fed by hand (no bus, no file)."""

import math

from foxglove.messages import SceneUpdate

from platoon.io.messages import encode
from platoon.io.scene import SCENE_TOPIC, TF_TOPIC, SceneBuilder

RUN = "platoon/scene"


def pose(robot: str, t: float, x: float, y: float = 0.0, theta: float = 0.0):
    return f"{RUN}/world/{robot}/pose", {"t": t, "x": x, "y": y, "theta": theta, "robot": robot}


def feed_tick(builder: SceneBuilder, t: float, xs: dict) -> list:
    out = []
    for robot, x in xs.items():
        out += builder.feed(*pose(robot, t, x))
    return out


def scene_of(out, decode_proto):
    (d,) = [d for d in out if d.topic == SCENE_TOPIC]
    return decode_proto(d.schema.name, bytes(d.schema.data), d.payload)


def test_gaps_and_wheels_follow_the_messages(decode_proto):
    b = SceneBuilder(followers=2, d_safe=0.15, robot_radius=0.035, period=0.055)
    out = feed_tick(b, 0.0, {"leader": 1.0, "f1": 0.8, "f2": 0.55})
    gaps = {d.topic: d.payload for d in out if d.topic.endswith("/gap")}
    assert gaps == {
        "foxglove/f1/gap": encode({"d_safe": 0.15, "gap": 0.19999999999999996, "t": 0.0}),
        "foxglove/f2/gap": encode({"d_safe": 0.15, "gap": 0.25, "t": 0.0}),
    }
    assert [d.topic for d in out].count(TF_TOPIC) == 3 and len(
        [d for d in out if d.topic == SCENE_TOPIC]
    ) == 1
    # Within the period: nothing derived; at the next period, everything again.
    assert feed_tick(b, 0.0275, {"leader": 1.0, "f1": 0.8, "f2": 0.55}) == []
    assert len(feed_tick(b, 0.055, {"leader": 1.0, "f1": 0.8, "f2": 0.55})) == 6
    (wheels,) = b.feed(f"{RUN}/cmd/f1", {"t": 0.11, "tick": 1, "omega_l": 1.5, "omega_r": -2.0})
    assert wheels.topic == "foxglove/f1/wheels" and wheels.encoding == "json"
    assert wheels.payload == encode({"omega_l": 1.5, "omega_r": -2.0, "t": 0.11})
    assert b.feed("platoon/elsewhere", {"t": 0.0}) == [] and b.feed(f"{RUN}/cmd/f1", None) == []


def test_stale_and_braked_robots_turn_grey_and_back(decode_proto):
    b = SceneBuilder(followers=1, d_safe=0.15, robot_radius=0.035, period=0.055)
    colours = []

    def colour_of_f1(t):
        scene = scene_of(feed_tick(b, t, {"leader": 1.0, "f1": 0.8}), decode_proto)
        (f1,) = [e for e in scene.entities if e.id == "f1"]
        c = f1.cylinders[0].color
        colours.append((round(c.r, 2), round(c.g, 2), round(c.b, 2)))

    colour_of_f1(0.0)
    b.feed(f"{RUN}/mpc/f1/diagnostics", {"t": 0.06, "tick": 1, "status": "stale", "feasible": False})
    colour_of_f1(0.11)
    b.feed(
        f"{RUN}/mpc/f1/diagnostics",
        {
            "t": 0.2,
            "tick": 2,
            "feasible": True,
            "cost": 1.0,
            "modes": [4, 4],
            "reference": [0.9, 0.0, 0.0],
            "predicted": [[0.81, 0], [0.82, 0]],
        },
    )
    colour_of_f1(0.22)
    b.feed(f"{RUN}/world/events", {"t": 0.3, "kind": "watchdog_brake", "robots": ["f1"]})
    colour_of_f1(0.33)
    b.feed(f"{RUN}/cmd/f1", {"t": 0.4, "tick": 4, "omega_l": 1.0, "omega_r": 1.0})
    colour_of_f1(0.44)
    grey = (0.35, 0.35, 0.35)
    assert colours[1] == colours[3] == grey and colours[0] == colours[2] == colours[4] != grey
    scene = scene_of(feed_tick(b, 0.55, {"leader": 1.0, "f1": 0.8}), decode_proto)
    f1 = next(e for e in scene.entities if e.id == "f1")
    (ref,) = f1.spheres
    assert math.isclose(ref.pose.position.x, 0.9) and [len(line.points) for line in f1.lines] == [3]
    assert SceneUpdate.get_schema().name == "foxglove.SceneUpdate"


def test_a_follower_shows_the_plan_its_predecessor_sent_it_over_the_radio(decode_proto):
    """Beside its own predicted path: the newest plan of its predecessor in the radio's ready (issue 27)."""
    b = SceneBuilder(followers=2, d_safe=0.15, robot_radius=0.035, period=0.055)
    plan = {"robot": "f1", "tick": 0, "t": 0.0, "plan": [[0.81, 0.0, 0.0], [0.82, 0.0, 0.0]]}
    not_its = {"robot": "leader", "tick": 0, "t": 0.0, "plan": [[9.0, 9.0, 0.0]]}
    ready = {"t": 0.11, "tick": 1, "plans": {"f2": [not_its, plan], "f7": [plan], "f1": "junk"}}
    assert b.feed(f"{RUN}/radio/ready", ready) == []
    scene = scene_of(feed_tick(b, 0.11, {"leader": 1.0, "f1": 0.8, "f2": 0.55}), decode_proto)
    ents = {e.id: e for e in scene.entities}
    received = [ln for ln in ents["f2"].lines if len(ln.points) == 2 and ln.points[0].x == 0.81]
    assert len(received) == 1 and [p.x for p in received[0].points] == [0.81, 0.82]
    assert not any(p.x == 0.81 for ln in ents["f1"].lines for p in ln.points)  # f1 got none
