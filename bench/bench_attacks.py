"""Issue #9's attacks on real ``station up`` processes: the figures per case, and the flood
rates the 10 Hz loop survives with 0 overruns (prints a table, then one JSON object).

Each case is one ``station up --duration S`` of the 4-drone test fleet of
``tests/runtime/test_integration.py`` (its ``Run``/``Observer`` helpers: a Zenoh router on a
free 127.0.0.1 port, scouting off, the access rules on, per-run credentials), with the attack
of the case injected once every drone tracks. Per case: overruns, worst tick work (ms), worst
RMS tracking error (cm), final modes and exit status, as the station's closing summary says.

Flood ramp: one longer run; a flood at a rate (messages/s, paced in 10 ms batches) for
``--step-s`` seconds on one key, the station's overruns read from its tick echo
(``swarm/<fleet>/@station/tick``) before and after; the rate doubles until a step costs an
overrun or the publisher cannot go faster. Keys: ``swarm/itest/cf1/state`` from the
``sim-cf1`` worker's credentials (states stamped a day ago: refused, counted) and
``swarm/itest/@command`` from the operator's (fresh ``start`` commands, new seq each).

Usage: python bench/bench_attacks.py [--cases all|none|name,name] [--no-ramp] [--step-s 2]
Stops by itself (every process it starts is stopped by PID); all traffic on 127.0.0.1.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "runtime"))

from test_attacks import Watch, dropped, figures  # noqa: E402
from test_integration import (  # noqa: E402
    DRONES,
    Proc,
    Run,
    operator,
    station_argv,
    summary_of,
    write_fleet,
)

from station.config import load_fleet  # noqa: E402
from station.io.bus import BusError, ZenohBus  # noqa: E402
from station.io.security import worker_security  # noqa: E402
from station.messages import (  # noqa: E402
    Command,
    Setpoint,
    State,
    command_key,
    encode,
    new_sender_id,
    setpoint_key,
    state_key,
    station_alive_key,
    station_record_key,
)


def state_lie(seq: int, stamp: int, sender: str) -> bytes:
    return encode(State(seq=seq, stamp_ns=stamp, sender=sender, drone="cf1",
                        pos_m=(1.5, 1.5, 0.05), vel_mps=(0.0, 0.0, 0.0), yaw_rad=0.0))  # fmt: skip


def paced(publish: Callable[[int], None], rate: float, seconds: float) -> float:
    """Call ``publish(k)`` ``rate`` times a second for ``seconds`` (10 ms batches, catching up
    when late); returns the rate achieved."""
    t0 = time.monotonic()
    sent = 0
    while True:
        now = time.monotonic()
        if now - t0 >= seconds:
            break
        due = int(rate * min(now - t0 + 0.01, seconds))
        while sent < due:
            sent += 1
            publish(sent)
        time.sleep(max(0.0, 0.01 - (time.monotonic() - now)))
    return sent / (time.monotonic() - t0)


# --- the cases ---------------------------------------------------------------------------------


def case_baseline(run: Run, st: Proc, obs: Watch) -> str:
    return "no attack"


def case_outsider(run: Run, st: Proc, obs: Watch) -> str:
    fleet = load_fleet(run.fleet_path)
    try:
        ZenohBus(fleet.zenoh.client_of()).close()
        return "CONNECTED without credentials"
    except BusError:
        return "no credentials: BusError at connect"


def case_takeover(run: Run, st: Proc, obs: Watch) -> str:
    fleet = load_fleet(run.fleet_path)
    fake = new_sender_id()
    with ZenohBus(fleet.zenoh.client_of(), operator(run.creds)) as bus:
        tok = bus.declare_token(station_alive_key("itest", fake))
        for k in range(1000):
            sp = Setpoint(seq=10**12 + k, stamp_ns=time.time_ns(), sender=fake, drone="cf1",
                          thrust_mps2=0.0, roll_rad=0.0, pitch_rad=0.0, yawrate_rad_s=0.0,
                          v_mps2=(0.0, 0.0, 0.0), mode="stopped")  # fmt: skip
            bus.publish(setpoint_key("itest", "cf1"), encode(sp))
            bus.publish(state_key("itest", "cf2"), state_lie(10**12 + k, time.time_ns(), fake))
        tok.undeclare()
    return f"operator creds: 1000 setpoints seq 10**12 + fake states + station token; " \
           f"forged setpoints seen by the observer: {fake in obs.senders}"  # fmt: skip


def case_command_stop(run: Run, st: Proc, obs: Watch) -> str:
    fleet = load_fleet(run.fleet_path)
    with ZenohBus(fleet.zenoh.client_of(), operator(run.creds)) as bus:
        old = Command(seq=1, stamp_ns=time.time_ns() - 10 * 10**9, sender=new_sender_id(),
                      command="stop")  # fmt: skip
        bus.publish(command_key("itest"), encode(old))
    return "operator: Command{stop} stamped 10 s ago (a replay)"


def case_buggy_worker(run: Run, st: Proc, obs: Watch) -> str:
    fleet = load_fleet(run.fleet_path)
    sec = worker_security(fleet, "sim-cf1", run.creds / "sim-cf1.credentials")
    liar = new_sender_id()
    with ZenohBus(fleet.zenoh.client_of(), sec) as bus:
        now = time.time_ns()
        crash = state_lie(1, now, liar).replace(str(now).encode(), str(2**63).encode())
        with obs.cond:
            real, real_seq = obs.state_sender["cf1"]
        back = encode(State(seq=real_seq - 20, stamp_ns=now, sender=real, drone="cf1",
                            pos_m=(1.5, 1.5, 0.05), vel_mps=(0.0, 0.0, 0.0),
                            yaw_rad=0.0))  # fmt: skip
        for payload in (crash, state_lie(2, now - 86_400 * 10**9, liar),
                        state_lie(3, now + 3600 * 10**9, liar), back):  # fmt: skip
            n0 = len(obs.thrust["cf1"])
            bus.publish(state_key("itest", "cf1"), payload)
            obs.wait(lambda n0=n0: len(obs.thrust["cf1"]) >= n0 + 2, 2.0, "two ticks")
    return "sim-cf1 creds: stamp 2**63, a day old, an hour ahead, seq backwards"


def case_command_flood(run: Run, st: Proc, obs: Watch) -> str:
    fleet = load_fleet(run.fleet_path)
    sender = new_sender_id()
    with ZenohBus(fleet.zenoh.client_of(), operator(run.creds)) as bus:
        key = command_key("itest")
        t0, n = time.monotonic(), 0
        while time.monotonic() - t0 < 3.0:
            n += 1
            bus.publish(key, encode(Command(seq=n, stamp_ns=time.time_ns(), sender=sender,
                                            command="start")))  # fmt: skip
    return f"operator: {n / 3.0:.0f} commands/s for 3 s (as fast as one Python client goes)"


def case_status_flood(run: Run, st: Proc, obs: Watch) -> str:
    from station.messages import Status, status_key

    fleet = load_fleet(run.fleet_path)
    sec = worker_security(fleet, "sim-cf1", run.creds / "sim-cf1.credentials")
    sender = new_sender_id()
    with ZenohBus(fleet.zenoh.client_of(), sec) as bus:
        key = status_key("itest", "cf1")
        t0, n = time.monotonic(), 0
        while time.monotonic() - t0 < 3.0:
            n += 1
            bus.publish(key, encode(Status(seq=n, stamp_ns=time.time_ns(), sender=sender,
                                           drone="cf1", link="up")))  # fmt: skip
    return f"sim-cf1 creds: {n / 3.0:.0f} status/s for 3 s"


def case_second_station(run: Run, st: Proc, obs: Watch) -> str:
    tmp = Path(tempfile.mkdtemp(prefix="bench-second-"))
    second = Proc(station_argv("--fleet", str(run.fleet_path), "--no-spawn", "--log-dir",
                               str(tmp / "logs"), "--credentials-dir", str(tmp / "creds")),
                  run.env)  # fmt: skip
    try:
        code = second.wait(60.0)
    finally:
        if second.proc.poll() is None:
            second.proc.kill()
            second.wait(10.0)
        shutil.rmtree(tmp, ignore_errors=True)
    said = "another station" in second.text
    return f"second station --no-spawn: exit {code}, says another station: {said}"


def freeze(seconds: float) -> Callable[[Run, Proc, Watch], str]:
    def case(run: Run, st: Proc, obs: Watch) -> str:
        os.kill(st.proc.pid, signal.SIGSTOP)
        try:
            time.sleep(seconds)  # the fault being injected
        finally:
            os.kill(st.proc.pid, signal.SIGCONT)
        return f"SIGSTOP {seconds:g} s, SIGCONT"

    return case


def case_recorder_killed(run: Run, st: Proc, obs: Watch) -> str:
    os.kill(run.child_pids()["recorder"], signal.SIGKILL)
    st.wait_line(r"RECORDING LOST", 5.0)
    return "recorder SIGKILL"


CASES: dict[str, Callable[[Run, Proc, Watch], str]] = {
    "baseline": case_baseline,
    "outsider": case_outsider,
    "takeover": case_takeover,
    "command-stop": case_command_stop,
    "buggy-worker": case_buggy_worker,
    "command-flood": case_command_flood,
    "status-flood": case_status_flood,
    "second-station": case_second_station,
    "freeze-3s": freeze(3.0),
    "freeze-1s": freeze(1.0),
    "freeze-0.3s": freeze(0.3),
    "recorder-killed": case_recorder_killed,
}


def run_case(name: str, cache: Path, duration_s: float) -> dict[str, object]:
    tmp = Path(tempfile.mkdtemp(prefix=f"bench-{name}-"))
    run = Run(tmp, cache)
    try:
        st = run.start("--duration", f"{duration_s:g}")
        obs = Watch(run.fleet_path, run.creds)
        try:
            obs.wait_all("tracking", 30.0)
            obs.wait(lambda: len(obs.state_sender) == len(DRONES), 5.0, "states")
            what = CASES[name](run, st, obs)
            code = st.wait(60.0)
        finally:
            obs.close()
        summary = summary_of(st.text)
        out = {"case": name, "attack": what, "exit": code, **figures(summary),
               "dropped": dropped(summary),
               "modes_seen": {d: [m for _, m in obs.modes[d]] for d in DRONES}}  # fmt: skip
        out["errors"] = re.findall(r"ERROR: (.*)", summary)
        out["notes"] = [ln.strip() for ln in summary.splitlines() if "paused" in ln]
        out["faults"] = sorted(set(re.findall(r"^  cf\d\s+\w+\s+[\d.]+ cm\s+[\d.]+%  (.+)$",
                                              summary, re.M)) - {"-"})  # fmt: skip
        return out
    finally:
        run.cleanup()
        shutil.rmtree(tmp, ignore_errors=True)  # logs and credentials of the case


# --- the flood ramp ----------------------------------------------------------------------------


def ramp(cache: Path, step_s: float, max_rate: float) -> dict[str, object]:
    tmp = Path(tempfile.mkdtemp(prefix="bench-ramp-"))
    run = Run(tmp, cache)
    write_fleet(run.fleet_path, run.port, laps=40)  # 200 s of tracking: the ramp ends it
    fleet = load_fleet(run.fleet_path)
    results: dict[str, object] = {}
    try:
        st = run.start("--duration", "300")
        obs = Watch(run.fleet_path, run.creds)
        overruns = {"n": 0, "ticks": 0}

        def on_tick(key: str, payload: bytes) -> None:
            rec = json.loads(payload)
            with obs.cond:
                overruns["n"] = rec["overruns_total"]
                overruns["ticks"] = rec["seq"]
                obs.cond.notify_all()

        obs.bus.subscribe(station_record_key("itest", "tick"), on_tick)
        try:
            obs.wait_all("tracking", 30.0)
            liar = new_sender_id()
            wsec = worker_security(fleet, "sim-cf1", run.creds / "sim-cf1.credentials")
            w = ZenohBus(fleet.zenoh.client_of(), wsec)
            op = ZenohBus(fleet.zenoh.client_of(), operator(run.creds))
            cmd_sender = new_sender_id()
            floods = {
                "state swarm/itest/cf1/state (sim-cf1, stamped a day ago)": lambda k: w.publish(
                    state_key("itest", "cf1"), state_lie(k, time.time_ns() - 86_400 * 10**9, liar)),
                "command swarm/itest/@command (operator, fresh start)": lambda k: op.publish(
                    command_key("itest"), encode(Command(seq=k, stamp_ns=time.time_ns(),
                                                         sender=cmd_sender, command="start"))),
            }  # fmt: skip
            for label, publish in floods.items():
                # settle first: 20 ticks in a row without an overrun (the last flood's backlog)
                with obs.cond:
                    calm = {"since": overruns["ticks"], "o": overruns["n"]}

                def settled(calm=calm) -> bool:
                    if overruns["n"] != calm["o"]:
                        calm["since"], calm["o"] = overruns["ticks"], overruns["n"]
                    return overruns["ticks"] >= calm["since"] + 20

                obs.wait(settled, 30.0, "20 ticks without an overrun")
                steps = []
                rate, survived, limit = 500.0, 0.0, f"max rate {max_rate:g}/s reached"
                seq_base = [0]

                def pub(k: int, publish=publish, seq_base=seq_base) -> None:
                    publish(seq_base[0] + k)

                while rate <= max_rate:
                    with obs.cond:
                        o0, t0 = overruns["n"], overruns["ticks"]
                    got = paced(pub, rate, step_s)
                    seq_base[0] += int(rate * step_s) + 10
                    # the tick after the step: its overruns count the step's last tick too
                    obs.wait(lambda t0=t0: overruns["ticks"] >= t0 + int(step_s * 10) + 2, 5.0,
                             "ticks")  # fmt: skip
                    with obs.cond:
                        o1, t1 = overruns["n"], overruns["ticks"]
                    steps.append({"rate": rate, "achieved": round(got), "overruns": o1 - o0,
                                  "ticks": t1 - t0})  # fmt: skip
                    print(
                        f"  flood {label}: {rate:.0f}/s asked, {got:.0f}/s sent, "
                        f"overruns {o1 - o0} in {t1 - t0} ticks",
                        file=sys.stderr,
                        flush=True,
                    )
                    if o1 - o0 > 0:
                        limit = f"overruns at {got:.0f}/s"
                        break
                    survived = got
                    if got < 0.8 * rate:
                        limit = "the publisher's ceiling (one Python client): at least this"
                        break
                    rate *= 2
                results[label] = {"survived_rate": round(survived), "limit": limit,
                                  "steps": steps}  # fmt: skip
            w.close()
            op.close()
            st.proc.send_signal(signal.SIGINT)  # land
            st.wait(60.0)
        finally:
            obs.close()
        summary = summary_of(st.text)
        results["run"] = figures(summary) | {"dropped": dropped(summary)}
        return results
    finally:
        run.cleanup()
        shutil.rmtree(tmp, ignore_errors=True)  # logs and credentials of the case


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="all")
    ap.add_argument("--duration", type=float, default=8.0, help="each case's --duration (s)")
    ap.add_argument("--no-ramp", action="store_true")
    ap.add_argument("--step-s", type=float, default=2.0)
    ap.add_argument("--max-rate", type=float, default=256_000.0)
    args = ap.parse_args()
    cache = Path(os.environ.get("STATION_CACHE_DIR") or tempfile.mkdtemp(prefix="bench-cache-"))
    os.environ["STATION_CACHE_DIR"] = str(cache)
    choice = {"all": list(CASES), "none": []}
    names = choice[args.cases] if args.cases in choice else args.cases.split(",")
    rows = []
    print(f"{'case':<16} {'exit':>4} {'overruns':>8} {'max tick':>9} {'worst rms':>9}  final modes"
          "  | dropped")  # fmt: skip
    for name in names:
        r = run_case(name, cache, args.duration)
        rows.append(r)
        rms = "-" if r["worst_rms_cm"] is None else f"{r['worst_rms_cm']:.2f} cm"
        print(f"{name:<16} {r['exit']:>4} {r['overruns']:>4}/{r['ticks']:<3} "
              f"{r['max_tick_ms']:>6.2f} ms {rms:>9}  {r['final']}  | {r['dropped']}  "
              f"[{r['attack']}] faults {r['faults'] or '-'}", flush=True)  # fmt: skip
    out: dict[str, object] = {"cases": rows}
    if not args.no_ramp:
        out["flood"] = ramp(cache, args.step_s, args.max_rate)
        for label, v in out["flood"].items():  # type: ignore[union-attr]
            if label != "run":
                print(f"flood {label}: survives {v['survived_rate']}/s with 0 overruns "
                      f"(ramp ended by {v['limit']})")  # fmt: skip
    print(json.dumps(out))


if __name__ == "__main__":
    main()
