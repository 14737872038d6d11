"""``station replay`` and ``station regions``: look at a recorded run, draw explicit laws.

    station replay LOG.mcap [LOG2.mcap ...] [--json] [--check] [--plot OUT.png]
                   [--publish [--rate R] [--fleet NAME] [--connect EP | --listen EP]]
                   [--live [HOST:PORT] [--rate R]]
    station regions [--horizon N] [--plot OUT.png] [--json]

A plugin of :mod:`station.cli.main` (``register(subparsers)``); ``main(argv)`` runs it alone.
Exit status: 0 success, 1 ``--check`` found a difference (or a run-time failure), 2 bad input.
Several logs are the shards of one run (``station.analysis.runs``): summarized, checked and
replayed as one; logs of different runs are refused (exit 2).
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
from typing import Any

from station.errors import ConfigError

AXES = ("x", "y", "z")


# --- replay -----------------------------------------------------------------------------------


def cmd_replay(args: argparse.Namespace) -> int:
    from station.analysis.check import check, default_controller
    from station.analysis.logs import load_log
    from station.analysis.runs import merge_runs, summarize_run

    if args.rate is not None and not args.rate >= 0:
        raise ConfigError(f"--rate must be >= 0 (0: as fast as possible), got {args.rate}")
    logs = [load_log(path) for path in args.log]
    log = merge_runs(logs)
    out: dict[str, Any] = summarize_run(logs)
    status = 0
    if args.check:
        from station.io.console import Console

        stderr = Console(sys.stderr, live=False)  # stdout stays one JSON object with --json
        result = check(log, lambda fleet, ids: default_controller(fleet, ids, stderr.synthesizing))
        out["check"] = result.to_dict()
        status = 0 if result.ok else 1
    if args.plot:
        from station.analysis.plots import plot_run

        out["plot"] = plot_run(log, args.plot)
    if args.publish:
        out["publish"] = _publish(log, args)
    if args.live is not None:
        out["live"] = _live(log, args)
    if args.json:
        print(json.dumps(out))
    else:
        _print_summary(out)
    return status


def _publish(log: Any, args: argparse.Namespace) -> dict[str, Any]:
    from station import messages
    from station.analysis.publish import publish
    from station.config import ZenohSettings
    from station.io.bus import ZenohBus

    try:
        fleet = log.fleet()
    except ConfigError:
        fleet = None
    if args.connect:
        settings = ZenohSettings(mode="client", listen=[], connect=list(args.connect))
    elif args.listen:
        settings = ZenohSettings(mode="router", listen=list(args.listen))
    elif fleet is not None:
        settings = fleet.zenoh
    else:
        raise ConfigError(f"{log.path}: no recorded fleet: give --connect or --listen")
    name = args.fleet or (f"{fleet.name}-replay" if fleet is not None else None)
    if name is None:
        raise ConfigError(f"{log.path}: no recorded fleet name: give --fleet")
    try:
        messages.fleet_prefix(name)
    except ValueError as exc:
        raise ConfigError(f"--fleet: {exc}") from None
    rate = math.inf if args.rate == 0 else (args.rate or 1.0)
    stop = threading.Event()
    previous = signal.getsignal(signal.SIGINT)
    in_main = threading.current_thread() is threading.main_thread()
    if in_main:
        signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        with ZenohBus(settings) as bus:
            report = publish(log, bus, name, rate, stop=stop)
    finally:
        if in_main:
            signal.signal(signal.SIGINT, previous)
    return {
        "fleet": name,
        "rate": rate if math.isfinite(rate) else None,
        "published": report.published,
        "keys": report.keys,
        "seconds": round(report.duration_s, 3),
        "stopped": report.stopped,
        "mode": settings.mode,
        "endpoints": settings.connect or settings.listen,
    }


def _live(log: Any, args: argparse.Namespace) -> dict[str, Any]:
    """Serve the log to Foxglove with its timing, then keep serving until Ctrl-C."""
    from station.analysis.publish import feed
    from station.analysis.summary import limits_of
    from station.cli.up import live_settings
    from station.io.live import LiveView, scene_spec, topics_for

    settings = live_settings(args)
    assert settings is not None  # --live was given
    try:
        fleet = log.fleet()
    except ConfigError:
        fleet = None
    lim = limits_of(log)
    rate = math.inf if args.rate == 0 else (args.rate or 1.0)
    stop = threading.Event()
    handlers = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            handlers[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        with LiveView(settings, topics_for(list(log.drones)),
                      scene=scene_spec(fleet, lim.tmax_mps2, lim.eps_max_rad)) as live:  # fmt: skip
            print(f"live view on {live.path} replaying {log.path} at rate "
                  f"{'max' if not math.isfinite(rate) else f'{rate:g}'} (Ctrl-C stops)",
                  file=sys.stderr, flush=True)  # fmt: skip
            report = feed(log, live, rate, stop=stop)
            live.wait_idle()
            if not stop.is_set():
                print(f"replay done ({report.published} messages in {report.duration_s:.1f} s); "
                      "still serving until Ctrl-C", file=sys.stderr, flush=True)  # fmt: skip
            stop.wait()
            problems = live.problems()
            url = live.path
    finally:
        for sig, old in handlers.items():
            signal.signal(sig, old)
    return {"url": url, "fed": report.published, "topics": report.keys,
            "seconds": round(report.duration_s, 3), "completed": not report.stopped,
            "problems": problems}  # fmt: skip


def _f(x: float | None, fmt: str = ".3g") -> str:
    return "-" if x is None else format(x, fmt)


SEPARATION_ROWS = 10
"""Pairs listed by the readable summary (closest first); ``--json`` has them all (above ~200
drones, the pairs that came within the summary's ``reach``)."""


def _print_separation(sep: dict[str, Any] | None) -> None:
    from station.cli.common import print_table

    if not sep or not sep["pairs"]:
        print("separation no pair of drones in flight")
        return
    inside = sep["inside"]
    print(
        f"separation closest {sep['min_normalized']:.2f} of the ellipsoid (1 = touching; "
        f"radii from the {sep['radii_source']}), "
        + (f"{inside} pair(s) INSIDE" if inside else "no pair inside")
        + (f", every {sep['stride']}th state" if sep["stride"] > 1 else "")
        + (f"; pairs that came within {sep['reach']:.2f} only" if sep.get("reach") else "")
    )
    rows = [
        {"pair": f"{r['a']}-{r['b']}", "min": f"{r['min_normalized']:.3f}",
         "distance_m": f"{r['min_m']:.3f}", "t_s": f"{r['t_s']:+.3f}"}
        for r in sep["pairs"][:SEPARATION_ROWS]
    ]  # fmt: skip
    print_table(rows, list(rows[0]))
    if len(sep["pairs"]) > SEPARATION_ROWS:
        print(f"          ... {len(sep['pairs']) - SEPARATION_ROWS} more pairs (--json)")


def _print_summary(s: dict[str, Any]) -> None:
    from station.cli.common import print_table

    state = "complete"
    if s["truncated"]:
        damaged = s["end_reason"].startswith("damaged")
        state = "DAMAGED: only the sound part is read" if damaged else "CUT SHORT: no summary"
    print(f"log       {s['path']}  ({state})")
    print(f"fleet     {s['fleet'] or '?'}: {len(s['drones'])} drone(s) {' '.join(s['drones'])}")
    print(f"duration  {s['duration_s']:.3f} s, {s['messages']} messages")
    if s["truncated"]:
        print(
            f"ends at   last message +{s['last_message_s']:.3f} s "
            f"(log time {s['last_message_ns']} ns): {s['end_reason']}"
        )
    lim = s["limits"]
    print(
        f"limits    Tmax {lim['tmax_mps2']:.4g} m/s^2, Tmin {lim.get('tmin_mps2', 0.0):.4g} m/s^2, "
        f"eps_max {lim['eps_max_rad']:.4g} rad "
        f"({lim['source']})"
    )
    rows = []
    for name, d in s["per_drone"].items():
        use = d["input_use"]
        rows.append(
            {
                "drone": name,
                "rms_x_cm": _f(None if d["rms_m"]["x"] is None else 100 * d["rms_m"]["x"], ".3f"),
                "rms_y_cm": _f(None if d["rms_m"]["y"] is None else 100 * d["rms_m"]["y"], ".3f"),
                "rms_z_cm": _f(None if d["rms_m"]["z"] is None else 100 * d["rms_m"]["z"], ".3f"),
                "samples": d["samples"],
                "T/Tmax": _f(use["thrust"] and use["thrust"]["max"], ".3f"),
                "|roll|/eps": _f(use["roll"] and use["roll"]["max"], ".3f"),
                "|pitch|/eps": _f(use["pitch"] and use["pitch"]["max"], ".3f"),
                "hover_est_g": _f(d.get("hover_estimate_g"), "+.4f"),
                "modes": len(d["modes"]),
            }
        )
    print(f"tracking  state vs reference, matched by {s['time_base']} time")
    if rows:
        print_table(rows, list(rows[0]))
    t = s["ticks"]
    if t["count"]:
        c = t["compute_ms"]
        print(
            f"ticks     {t['count']}, overruns {t['overruns']}, missed {t['missed_seq']}, "
            f"compute mean {c['mean']:.3f} / p99 {c['p99']:.3f} / max {c['max']:.3f} ms, "
            f"longest period {_f(t['max_period_s'], '.3f')} s"
        )
        for k, v in t.get("diagnostics", {}).items():
            print(f"          {k}: {v}")
    else:
        print("ticks     none recorded")
    for shard in s.get("shards", []):
        st = shard["ticks"]
        print(f"shard     {shard['name']}: {shard['path']} ({' '.join(shard['drones'])}; "
              f"{st['count']} ticks, overruns {st.get('overruns', 0)})")  # fmt: skip
    workers = [
        f"{name} {' '.join(f'{k}={v}' for k, v in d['worker']['counters'].items()) or '-'}"
        for name, d in s["per_drone"].items()
        if d["worker"] is not None
    ]
    if workers:
        print(f"workers   (last Status) {'; '.join(workers)}")
    bad = s["malformed"]
    print(f"malformed {bad['total']}" + (f" {bad['by_topic']}" if bad["total"] else ""))
    for e in bad["examples"]:
        print(f"          {e}")
    print("modes")
    for name, d in s["per_drone"].items():
        for m in d["modes"]:
            print(f"  {m['t_s']:+9.3f} s  {name:<8} {m['mode']:<9} {m['reason']}")
    _print_separation(s.get("separation"))
    faults = s["faults"]
    print(f"faults    {len(faults) or 'none'}")
    for f in faults:
        print(f"  {f['t_s']:+9.3f} s  {f['drone']:<8} {f['mode']:<9} {f['reason']}")
    requests = s.get("requests") or []
    if requests:  # an interactive run (station up --interactive)
        refused = sum(not r["accepted"] for r in requests)
        print(f"requests  {len(requests)} ({refused} refused)")
        for r in requests:
            verdict = "accepted" if r["accepted"] else "REFUSED"
            who = ",".join(r["drones"]) or "-"
            print(f"  {r['t_s']:+9.3f} s  {r['request']:<8} {who:<12} {verdict} {r['reason']}")
    if "check" in s:
        c = s["check"]
        verdict = "OK" if c["ok"] else "FAILED"
        m = c["max_abs"]
        print(
            f"check     {verdict}: {c['compared']} setpoints re-run "
            f"({c['explicit_inputs']} from recorded inputs, the others inferred; "
            f"{c['skipped_dead_reckoned']} dead-reckoned skipped, {c['unmatched']} unmatched), "
            f"tolerance {c['tolerance']:g}"
        )
        print(
            f"          max |diff| thrust {m['thrust']:.3g} m/s^2, roll {m['roll']:.3g} rad, "
            f"pitch {m['pitch']:.3g} rad, v {m['v']:.3g} m/s^2"
        )
        print(
            f"          laws {'match' if c['laws_ok'] else 'DIFFER'}: "
            f"recorded {c['laws_recorded']}, rebuilt {c['laws_rebuilt']}"
        )
        if c["worst"] and not c["ok"]:
            w = c["worst"]
            print(
                f"          worst: {w['drone']} at +{w['t_s']:.3f} s {w['quantity']} "
                f"recorded {w['recorded']} recomputed {w['recomputed']}"
            )
        for p in c["problems"]:
            print(f"          {p}")
        for n in c["notes"]:
            print(f"          note: {n}")
    if "plot" in s:
        print(f"plot      {s['plot']}")
    if "live" in s:
        v = s["live"]
        state = "whole log" if v["completed"] else "stopped early"
        print(f"live      {v['fed']} messages on {v['topics']} topics served on {v['url']} "
              f"in {v['seconds']} s ({state})")  # fmt: skip
        for p in v["problems"]:
            print(f"          {p}")
    if "publish" in s:
        p = s["publish"]
        print(
            f"publish   {p['published']} messages on {p['keys']} keys under swarm/{p['fleet']} "
            f"in {p['seconds']} s ({p['mode']} {p['endpoints']})"
        )


# --- regions ----------------------------------------------------------------------------------


def cmd_regions(args: argparse.Namespace) -> int:
    from station.analysis.plots import plot_regions
    from station.control import AxisProblem, cached_law

    if args.fleet or args.log:
        # the tracking laws a fleet's mission is flown with (problems built by the controller)
        from station.analysis.check import default_controller
        from station.analysis.logs import load_log
        from station.config import load_fleet

        fleet = load_fleet(args.fleet) if args.fleet else load_log(args.log).fleet()
        from station.io.console import Console

        notice = Console(sys.stderr, live=False).synthesizing
        ctrl = default_controller(fleet, fleet.drone_ids, notice)
        problems, laws = list(ctrl.problems), list(ctrl.laws)
        source = args.fleet or f"{args.log} (recorded fleet)"
    else:
        problems = [AxisProblem.paper(a, args.horizon) for a in AXES]
        laws = [cached_law(p)[0] for p in problems]
        source = f"paper problems, Np = {args.horizon}"
    out: dict[str, Any] = {
        "source": source,
        "horizon": problems[0].horizon,
        "axes": {
            a: {"regions": law.n_critical, "stored": law.n_regions, "key": law.key}
            for a, law in zip(AXES, laws, strict=True)
        },
    }
    if args.plot:
        feasible = [p.feasible_set[2] for p in problems]
        out["plot"] = plot_regions(laws, args.plot, feasible=feasible)
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{source}")
        for a, v in out["axes"].items():
            print(f"axis {a}: {v['regions']} regions  key {v['key']}")
        if args.plot:
            print(f"plot {out['plot']}")
    return 0


# --- wiring -----------------------------------------------------------------------------------


def register(subparsers: Any) -> None:
    """Add ``replay`` and ``regions`` to the ``station`` command line."""
    p = subparsers.add_parser("replay", help="summarize, check, plot or republish a run's log")
    p.add_argument("log", nargs="+",
                   help="an MCAP file written by the station (complete or cut short); several: "
                        "the shards' logs of one run, replayed as one")  # fmt: skip
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.add_argument(
        "--check",
        action="store_true",
        help="re-run the controller on the recorded inputs; exit 1 on a difference",
    )
    p.add_argument("--plot", metavar="OUT.png", help="positions and inputs against time")
    p.add_argument("--publish", action="store_true", help="republish the messages on Zenoh")
    p.add_argument(
        "--rate",
        type=float,
        default=None,
        help="--publish/--live speed-up (2: twice as fast; 0: as fast as possible)",
    )
    p.add_argument("--fleet", help="key namespace swarm/<FLEET> (default: <recorded>-replay)")
    from station.cli.up import add_live_arguments

    add_live_arguments(p, services=False)
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--connect",
        action="append",
        metavar="EP",
        help="connect as a client to this endpoint (e.g. tcp/127.0.0.1:7447)",
    )
    where.add_argument(
        "--listen", action="append", metavar="EP", help="listen as a router on this endpoint"
    )
    p.set_defaults(func=cmd_replay)

    p = subparsers.add_parser("regions", help="draw the critical regions of the explicit laws")
    p.add_argument("--horizon", type=int, default=30, help="prediction horizon Np")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--fleet", metavar="FLEET.yaml", help="the tracking laws of this fleet")
    src.add_argument("--log", metavar="LOG.mcap", help="the tracking laws of a recorded fleet")
    p.add_argument("--plot", metavar="OUT.png", help="write the figure here")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_regions)
