#!/usr/bin/env python3
"""Each drone's worst distance to its plan and worst time error in a ``utm4d demo --json --plot DIR``
run, the last ``--tail`` s of each plan left out (braking into the final waypoint):

    utm4d demo --scenario 4 --px4 ../shared/px4-sitl --json --plot out/ring_px4 > out/ring_px4.json
    python sitl/demo_errors.py out/ring_px4.json out/ring_px4
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from utm4d.generator import densify  # noqa: E402
from utm4d.tracking import read_log_csv, track_curve  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("json", help="the demo's --json output")
    ap.add_argument("folder", help="the demo's --plot folder (scenarioN_<id>.csv)")
    ap.add_argument("--tail", type=float, default=2.0, help="s at each plan's end left out (default 2)")
    args = ap.parse_args(argv)
    doc = json.loads(Path(args.json).read_text())
    worst_d = worst_t = 0.0
    for x in doc["drones"]:
        log = read_log_csv(Path(args.folder) / f"scenario{doc['scenario']}_{x['id']}.csv")
        wp = np.asarray(x["waypoints"], dtype=float)
        curve = densify(wp)
        s, dist = track_curve(log, curve)
        terr = np.array([curve.scheduled_time(si, ti) for si, ti in zip(s, log.t)]) - log.t
        body = (log.t >= wp[0, 3]) & (log.t <= wp[-1, 3] - args.tail)
        i = int(np.argmax(np.abs(terr) * body))
        print(f"{x['id']}: {dist[body].max():.2f} m, |time error| {abs(terr[i]):.2f} s at t {log.t[i]:.1f} s "
              f"(plan {wp[0, 3]:g}-{wp[-1, 3]:.1f} s)")
        worst_d, worst_t = max(worst_d, float(dist[body].max())), max(worst_t, abs(float(terr[i])))
    print(f"worst: {worst_d:.2f} m, {worst_t:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
