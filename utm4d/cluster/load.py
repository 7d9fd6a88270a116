"""The cluster under load: N simulated drone links over G gateways and M monitors of a real ``utm4d cluster``.

``python -m utm4d.cluster.load [--drones 5000] [--gateways 2] [--monitors 2] [--rate 1] [--tau 5]
[--delta 50] [--side 35400] [--tile-size 2000] [--block 6] [--duration 60]`` starts ``utm4d cluster``
(its own NATS, tokens file and data directory in a temporary directory, loopback only), connects
``--drones`` WebSocket clients (:class:`utm4d.loadtest.SimLink`: register, telemetry at ``--rate`` Hz
along the plan, revisions applied and acked), link k on gateway k mod G, and after every link
streams, measures ``--duration`` s and prints one JSON object:

- every monitor cycle that started in the window (from ``utm4d.stats.<monitor>`` on NATS): start lag
  after its slot, wall and compute time, drones in view and owned, tiles, revisions; late cycles
  (started > 0.1 tau after the slot or longer than tau) and missing slots;
- telemetry sent by the clients against taken by the gateways (lost must be 0), samples the gateways
  could not publish, latency p50 / p99 from the drone's sample time to the gateway and to the monitor;
- CPU cores used by each component (NATS, each gateway, each monitor, this generator) in the window,
  with the per-component throughput: samples per second per gateway core, cycle time per drone in
  view, NATS messages per core;
- ``targets``: every cycle on time, nothing lost, latency p99 to the monitors <= 0.5 s. Exit 1 if one is missed.

The paper's density (4 UAVs/km^2) at 5000 drones is a 35.4 km square (``--side 35400``).
``--monitor-nice N`` runs the monitors N nice levels below the rest: on one shared machine the
drone-facing gateways come first, as they would on nodes of their own.

``python -m utm4d.cluster.load --tile-sweep`` starts no cluster: it times a monitor's cycle (the hub's
``monitoring_cycle`` on the same plans, no sockets) on 4x4, 8x8 and 16x16 tiles at 4, 16 and 64
drones per tile; ``--ownership SIDE [--block B]`` how the rendezvous owners share out SIDE x SIDE
tiles over 35 to 100 monitors (tiles owned and in view, mean and busiest): the inputs of the
scaling model in docs/cluster.md.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..loadtest import SimLink, _cpu_seconds, make_plans
from .launcher import free_port
from .tiles import Tile

REGISTER_BATCH = 250  # links registering at once


def _tokens(path: Path, plans: list[dict[str, Any]]) -> dict[str, str]:
    import secrets

    tokens = {p["id"]: secrets.token_urlsafe(18) for p in plans}
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write("".join(f"{p['id']}: {{token: {tokens[p['id']]}, priority: {p['priority']}}}\n" for p in plans))
    return tokens


async def _link(ln: SimLink, stop: asyncio.Event, phase: float) -> None:
    """A simulated drone that, like HubClient, registers again when the gateway asks it to (1013)."""
    from websockets.exceptions import ConnectionClosed

    for attempt in range(20):
        try:
            return await ln.run(stop, phase)
        except ConnectionClosed as e:
            if ln.accepted.is_set() or e.rcvd is None or e.rcvd.code != 1013:
                raise
            ln.retries = getattr(ln, "retries", 0) + 1
            await asyncio.sleep(min(0.5 * 2 ** attempt, 5.0))
    raise RuntimeError(f"{ln.id}: not registered after 20 attempts")


def _pct(values: list[float]) -> dict[str, Any]:
    if not values:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    a = np.asarray(values, dtype=float)
    return {"n": int(a.size), "p50": round(float(np.percentile(a, 50)), 4), "p99": round(float(np.percentile(a, 99)), 4),
            "max": round(float(a.max()), 4)}


async def run_load(drones: int = 5000, gateways: int = 2, monitors: int = 2, duration: float = 60.0, rate: float = 1.0,
                   tau: float = 5.0, delta: float = 50.0, side: float = 35400.0, tile_size: float = 2000.0,
                   block: int = 6, horizon: float = 60.0, seed: int = 0, workdir: str | Path | None = None,
                   monitor_nice: int = 0) -> dict[str, Any]:
    import httpx
    import nats

    with tempfile.TemporaryDirectory(prefix="utm4d-cluster-load-") as tmp:
        work = Path(workdir) if workdir is not None else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        plans = make_plans(drones, duration + 120.0, tau, seed, side)
        tokens = _tokens(work / "tokens.yaml", plans)
        port = free_port()
        while any(free_port() == port + k for k in range(1, gateways)):
            port = free_port()
        cmd = [sys.executable, "-m", "utm4d.cli", "cluster", "--data-dir", str(work / "cluster"), "--port", str(port),
               "--gateways", str(gateways), "--monitors", str(monitors), "--tau", str(tau), "--delta", str(delta),
               "--horizon", str(horizon), "--tile-size", str(tile_size), "--block", str(block),
               "--cluster-max-speed", "8.5", "--lost-after", str(max(3.0, 4.0 / rate)),
               "--tokens", str(work / "tokens.yaml"), "--log-level", "warning"]
        err = open(work / "cluster.err", "wb")
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)
        cycles: list[dict[str, Any]] = []
        try:
            t0 = time.monotonic()
            info_path = work / "cluster" / "cluster.json"
            while not info_path.exists():
                if proc.poll() is not None or time.monotonic() - t0 > 90:
                    raise RuntimeError(f"utm4d cluster did not start: {(work / 'cluster.err').read_bytes()[-2000:]!r}")
                await asyncio.sleep(0.1)
            info = json.loads(info_path.read_text())
            pids = {c["id"]: c["pid"] for c in info["components"]}
            for c in info["components"]:  # on one shared machine: the drone-facing gateways first
                if c["role"] == "monitor" and monitor_nice:
                    os.setpriority(os.PRIO_PROCESS, c["pid"], os.getpriority(os.PRIO_PROCESS, c["pid"]) + monitor_nice)
            urls = [f"http://127.0.0.1:{port + k}" for k in range(gateways)]
            nc = await nats.connect(info["nats"])

            async def on_stats(msg: Any) -> None:
                cycles.append(json.loads(msg.data))

            await nc.subscribe("utm4d.stats.>", cb=on_stats)
            epoch = time.time() + 5.0
            links = [SimLink(urls[k % gateways], p, tokens[p["id"]], epoch, rate) for k, p in enumerate(plans)]
            stop = asyncio.Event()
            rnd = random.Random(seed)
            tasks: list[asyncio.Task[None]] = []
            reg_start = time.monotonic()
            try:
                for k in range(0, len(links), REGISTER_BATCH):  # registrations in batches, each one awaited
                    batch = links[k:k + REGISTER_BATCH]
                    tasks += [asyncio.create_task(_link(ln, stop, rnd.uniform(0, 1.0 / rate))) for ln in batch]
                    deadline = time.monotonic() + 300
                    while not all(ln.accepted.is_set() for ln in batch):
                        dead = [t for t in tasks if t.done()]
                        if dead or time.monotonic() > deadline:
                            why = dead[0].exception() if dead and not dead[0].cancelled() else "timeout"
                            raise RuntimeError(f"registration {k}..{k + len(batch)}: {why!r}")
                        await asyncio.sleep(0.05)
                registration_s = time.monotonic() - reg_start
                await asyncio.sleep(2.0 / rate + 2 * tau)  # every link streaming, the monitors' cycles with all of them
                async with httpx.AsyncClient(timeout=60) as http:
                    stats0 = [(await http.get(f"{u}/stats")).json() for u in urls]
                    window = time.time()
                    sent0 = {ln.id: ln.sent for ln in links}
                    cpu0 = {k: _cpu_seconds(v) for k, v in pids.items()}
                    cpu0["load_generator"] = _cpu_seconds()
                    load0 = os.getloadavg()[0]
                    started = time.monotonic()
                    await asyncio.sleep(duration)
                    elapsed = time.monotonic() - started
                    cpu1 = {k: _cpu_seconds(v) for k, v in pids.items()}
                    cpu1["load_generator"] = _cpu_seconds()
                    load1 = os.getloadavg()[0]
                    end = time.time()
                    stats1 = [(await http.get(f"{u}/stats", params={"since": window})).json() for u in urls]
            finally:
                stop.set()
                results = await asyncio.gather(*tasks, return_exceptions=True)
            await asyncio.sleep(1.0)
            async with httpx.AsyncClient(timeout=60) as http:
                final = [(await http.get(f"{u}/stats")).json() for u in urls]
            await nc.close()
        finally:
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGINT)
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            err.close()
        failures = [f"{ln.id}: {type(r).__name__}: {r}" for ln, r in zip(links, results) if isinstance(r, BaseException)]
        received = {}
        for k, st in enumerate(final):
            per = st["telemetry_per_drone"]
            for ln in links[k::gateways]:
                received[ln.id] = per.get(ln.id, 0)
        lost = {ln.id: ln.sent - received.get(ln.id, 0) for ln in links if ln.sent != received.get(ln.id, 0)}
        win = [c for c in cycles if window <= c["time"] <= end]
        per_monitor: dict[str, Any] = {}
        for mid in sorted({c["member"] for c in cycles}):
            mine = [c for c in win if c["member"] == mid]
            slots = sorted(c["slot"] for c in mine)
            expected = int((end - window) // tau)
            per_monitor[mid] = {
                "cycles": len(mine), "slots_expected": expected,
                "slots_missed": max(expected - len(set(slots)), 0),
                "late": sum(bool(c["late"]) for c in mine),
                "lag_s": _pct([c["lag_s"] for c in mine]), "wall_s": _pct([c["wall_s"] for c in mine]),
                "compute_s": _pct([c["duration_s"] for c in mine if c["duration_s"] is not None]),
                "in_view": _pct([c["in_view"] for c in mine]), "owned": _pct([c["owned"] for c in mine]),
                "tiles": len(mine[-1]["tiles"]) if mine else 0,
                "revisions": sum(c["revisions"] or 0 for c in mine),
                "telemetry_latency_p99_s": max((c["telemetry_latency_s"]["p99"] or 0.0) for c in mine) if mine else None,
                "cpu_cores": round((cpu1[mid] - cpu0[mid]) / elapsed, 3),
            }
            cyc = [c for c in mine if c["duration_s"]]
            stages = sorted({k for c in cyc for k in (c.get("timings_s") or {})})
            per_monitor[mid]["stages_ms_p50"] = {k: round(1000.0 * float(np.median(
                [c["timings_s"][k] for c in cyc if k in (c.get("timings_s") or {})])), 1) for k in stages}
            per_monitor[mid]["compute_ms_per_1000_in_view"] = round(
                float(np.median([1000.0 * c["duration_s"] / max(c["in_view"], 1) * 1000 for c in cyc])), 2) if cyc else None
        gw = {}
        for k, (a, b) in enumerate(zip(stats0, stats1)):
            gid = f"g{k}"
            taken = b["telemetry_received"] - a["telemetry_received"]
            cores = (cpu1[gid] - cpu0[gid]) / elapsed
            gw[gid] = {"links": b["cluster"]["gateway"]["links"], "telemetry_per_s": round(taken / elapsed, 1),
                       "cpu_cores": round(cores, 3),
                       "telemetry_per_s_per_core": round(taken / elapsed / cores, 1) if cores > 0 else None,
                       "latency_to_gateway_s": b["telemetry_latency_s"],
                       "published": b["cluster"]["gateway"]["telemetry_published"],
                       "dropped": b["cluster"]["gateway"]["telemetry_dropped"]}
        sent = sum(ln.sent - sent0[ln.id] for ln in links)
        nats_cores = (cpu1["nats"] - cpu0["nats"]) / elapsed
        res = {
            "drones": drones, "gateways": gateways, "monitors": monitors, "side_m": side, "tile_size_m": tile_size,
            "block": block, "monitor_nice": monitor_nice, "rate_hz": rate, "tau_s": tau, "safety_distance_m": delta, "horizon_s": horizon,
            "duration_s": round(elapsed, 2),
            "registration_s": round(registration_s, 1), "registrations_per_s": round(drones / registration_s, 1),
            "monitors_in_window": per_monitor, "gateways_in_window": gw,
            "nats": {"cpu_cores": round(nats_cores, 3),
                     "messages_in_per_s_per_core": round(sent / elapsed / nats_cores, 1) if nats_cores > 0 else None},
            "load_generator_cpu_cores": round((cpu1["load_generator"] - cpu0["load_generator"]) / elapsed, 3),
            "machine": {"cores": os.cpu_count(), "load_average_1min": [round(load0, 2), round(load1, 2)]},
            "telemetry_sent_in_window": sent,
            "telemetry_sent": sum(ln.sent for ln in links), "telemetry_received": sum(received.values()),
            "messages_lost": sum(lost.values()), "lost_by_drone": dict(list(lost.items())[:10]),
            "not_published": sum(g["dropped"] for g in gw.values()),
            "client_errors": sum(len(ln.errors) for ln in links),
            "client_error_samples": [e for ln in links for e in ln.errors][:5],
            "client_failures": failures[:5], "revisions_received": sum(ln.revisions for ln in links),
            "registrations_retried": sum(getattr(ln, "retries", 0) for ln in links),
        }
        late = sum(v["late"] for v in per_monitor.values())
        missed = sum(v["slots_missed"] for v in per_monitor.values())
        p99 = max((v["telemetry_latency_p99_s"] or 0.0) for v in per_monitor.values()) if per_monitor else None
        res["targets"] = {
            "every_cycle_on_time": {"met": late == 0 and missed == 0 and len(per_monitor) == monitors,
                                    "late": late, "missed_slots": missed},
            "nothing_lost": {"met": res["messages_lost"] == 0 and res["not_published"] == 0 and not failures,
                             "lost": res["messages_lost"], "not_published": res["not_published"]},
            "latency_to_monitor_p99_le_0.5_s": {"met": p99 is not None and p99 <= 0.5, "p99_s": p99},
        }
        return res


def tile_sweep(tile_size: float = 2000.0, tau: float = 5.0, delta: float = 50.0, horizon: float = 60.0,
               per_tile: tuple[int, ...] = (4, 16, 64), sides: tuple[int, ...] = (4, 8, 16), seed: int = 0,
               repeat: int = 3) -> dict[str, Any]:
    """A monitor's cycle (the hub's ``monitoring_cycle``: estimate, detect, resolve; no sockets) on an
    area of ``side`` x ``side`` tiles holding ``per_tile`` drones each (4 per 2 km tile is the paper's
    4 UAVs/km^2): median seconds over ``repeat`` cycles a tau apart, per cycle, per tile and per drone."""
    from ..loadtest import cycle_only

    rows = []
    for k in sides:
        for d in per_tile:
            n = k * k * d
            res = cycle_only(n, k * tile_size, tau, delta, horizon, seed, repeat)
            sec = float(np.median([c["seconds"] for c in res["cycles"]]))
            stages = {st: round(float(np.median([c["stages_s"][st] for c in res["cycles"]])) * 1000.0, 1)
                      for st in res["cycles"][0]["stages_s"]}
            rows.append({"tiles": k * k, "drones_per_tile": d, "drones": n,
                         "density_per_km2": round(d / (tile_size / 1000.0) ** 2, 2), "cycle_s": round(sec, 4),
                         "ms_per_tile": round(1000.0 * sec / (k * k), 3), "us_per_drone": round(1e6 * sec / n, 1),
                         "conflicting_pairs": int(np.median([c["conflicting_pairs"] for c in res["cycles"]])),
                         "stages_ms": stages})
    return {"tile_size_m": tile_size, "tau_s": tau, "safety_distance_m": delta, "horizon_s": horizon, "rows": rows}


def ownership(side_tiles: int = 79, block: int = 6, monitors: tuple[int, ...] = (35, 50, 70, 100),
              halo: int = 1) -> dict[str, Any]:
    """How the rendezvous owners (:func:`utm4d.cluster.tiles.preferred_owner`) share out a square of
    ``side_tiles`` x ``side_tiles`` tiles in ``block`` x ``block`` blocks over M monitors: tiles owned
    and tiles in view (owned plus ``halo`` rings) per monitor, mean and max. Uniform traffic makes
    drones proportional to tiles (79 x 79 tiles of 2 km at 4 UAVs/km^2: 100 000 drones)."""
    from .tiles import dilate, preferred_owner

    tiles = [(i, j) for i in range(side_tiles) for j in range(side_tiles)]
    rows = []
    for n in monitors:
        members = [f"m{k}" for k in range(n)]
        owned: dict[str, set[Tile]] = {mb: set() for mb in members}
        for t in tiles:
            owned[preferred_owner(t, members, block)].add(t)  # type: ignore[index]
        inside = set(tiles)
        view = {mb: len(dilate(o, halo) & inside) if o else 0 for mb, o in owned.items()}
        own = {mb: len(o) for mb, o in owned.items()}
        rows.append({"monitors": n, "owned_mean": round(len(tiles) / n, 1), "owned_max": max(own.values()),
                     "in_view_mean": round(float(np.mean(list(view.values()))), 1), "in_view_max": max(view.values()),
                     "halo_factor_mean": round(float(np.mean(list(view.values()))) / (len(tiles) / n), 2),
                     "idle_monitors": sum(1 for v in own.values() if v == 0)})
    return {"side_tiles": side_tiles, "block": block, "halo_rings": halo, "rows": rows}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m utm4d.cluster.load", description=__doc__.split("\n\n")[0])
    ap.add_argument("--drones", type=int, default=5000)
    ap.add_argument("--gateways", type=int, default=2)
    ap.add_argument("--monitors", type=int, default=2)
    ap.add_argument("--duration", type=float, default=60.0, help="s of load after all links stream")
    ap.add_argument("--rate", type=float, default=1.0, help="telemetry Hz per drone")
    ap.add_argument("--tau", type=float, default=5.0)
    ap.add_argument("--delta", type=float, default=50.0)
    ap.add_argument("--side", type=float, default=35400.0, help="side of the square airspace, m (paper density at 5000)")
    ap.add_argument("--tile-size", type=float, default=2000.0)
    ap.add_argument("--block", type=int, default=6)
    ap.add_argument("--horizon", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workdir", default=None, help="keep the cluster's data and logs here (default: a temporary directory)")
    ap.add_argument("--monitor-nice", type=int, default=0, metavar="N",
                    help="run the monitors N nice levels below the rest (one shared machine: the gateways first)")
    ap.add_argument("--tile-sweep", action="store_true",
                    help="no cluster: time a monitor's cycle on 4x4, 8x8, 16x16 tiles at 4, 16, 64 drones per tile")
    ap.add_argument("--ownership", type=int, default=0, metavar="SIDE",
                    help="no cluster: how SIDE x SIDE tiles (in --block blocks) share out over 35, 50, 70, 100 monitors")
    args = ap.parse_args(argv)
    if args.ownership:
        print(json.dumps(ownership(args.ownership, args.block), indent=2))
        return 0
    if args.tile_sweep:
        print(json.dumps(tile_sweep(args.tile_size, args.tau, args.delta, args.horizon, seed=args.seed), indent=2))
        return 0
    for name in ("drones", "gateways", "monitors", "duration", "rate", "tau", "delta", "side", "tile_size", "block"):
        if not getattr(args, name) > 0:
            print(f"utm4d.cluster.load: --{name.replace('_', '-')}: must be positive", file=sys.stderr)
            return 2
    res = asyncio.run(run_load(args.drones, args.gateways, args.monitors, args.duration, args.rate, args.tau,
                               args.delta, args.side, args.tile_size, args.block, args.horizon, args.seed,
                               args.workdir, args.monitor_nice))
    print(json.dumps(res, indent=2))
    return 0 if all(t["met"] for t in res["targets"].values()) else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
