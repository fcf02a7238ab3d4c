"""An external leader, written with platoon's node SDK (a separate process): a slalom.

Forward at 6 cm/s, turning left and right (yaw rate 0.4 sin(0.5 t) rad/s).  Start a run that
leaves the leader out, then this, with the credentials file the run prints:

    platoon run --listen tcp/127.0.0.1:7447 --run-id demo --external leader
    python examples/external_leader.py --run demo --connect tcp/127.0.0.1:7447 \
        --auth recordings/demo.auth/leader.json
"""

import argparse
import math

from platoon.runtime.sdk import connect

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--run", required=True)
ap.add_argument("--connect", required=True)
ap.add_argument("--auth", default=None)
a = ap.parse_args()

with connect("leader", run=a.run, endpoint=a.connect, auth=a.auth) as node:
    r, l = node.config.robot.r, node.config.robot.l  # wheel radius, track [m]
    for tick, t in node.ticks():  # until the run's final tick
        v, w = min(0.06, 0.06 * t), 0.4 * math.sin(0.5 * t)  # [m/s], [rad/s]
        node.lead(tick, t, (v - w * l / 2) / r, (v + w * l / 2) / r)
