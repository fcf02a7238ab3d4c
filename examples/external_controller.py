"""An external follower controller, written with platoon's node SDK (a separate process).

Proportional on the distance and the bearing to the predecessor's newest frame.  Start a run that
leaves f1's controller out, then this, with the credentials file the run prints:

    platoon run --listen tcp/127.0.0.1:7447 --run-id demo --external controller-f1
    python examples/external_controller.py --run demo --connect tcp/127.0.0.1:7447 \
        --auth recordings/demo.auth/controller-f1.json
"""

import argparse
import math

from platoon.runtime.sdk import connect

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--run", required=True)
ap.add_argument("--connect", required=True)
ap.add_argument("--auth", default=None)
ap.add_argument("--robot", default="f1")
a = ap.parse_args()

with connect(f"controller-{a.robot}", run=a.run, endpoint=a.connect, auth=a.auth) as node:
    p = node.config.mpc_params()
    d_des = p.d_safe + p.margin + p.eps  # the distance it aims for
    for obs in node.observations(a.robot):
        own, lead = obs.latest(a.robot), obs.latest(obs.predecessor)
        if own is None or lead is None:  # nothing seen yet: stand
            node.command(obs, 0.0, 0.0, d_des=d_des)
            continue
        dx, dy = lead["x"] - own["x"], lead["y"] - own["y"]
        bearing = (math.atan2(dy, dx) - own["theta"] + math.pi) % (2 * math.pi) - math.pi
        v = max(0.0, min(0.08, 0.8 * (math.hypot(dx, dy) - d_des)))  # [m/s], never backwards
        w = 1.5 * bearing  # [rad/s]
        wheels = [max(-p.omega_max, min(p.omega_max, (v + s * w * p.l / 2) / p.r)) for s in (-1, 1)]
        node.command(obs, *wheels, d_des=d_des, diagnostics={"bearing": bearing})
