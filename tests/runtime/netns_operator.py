"""An operator inside a test host (network namespace): reports what it sees, sends commands.

    python tests/runtime/netns_operator.py --fleet F --connect tcp/127.0.0.1:7447

Joins as the fleet file's first operator. Prints one line per event, flushed:
``MODE <drone> <mode>`` on each setpoint mode change, ``DOWN <drone>`` when a drone that flew
(z > 0.3 m) is back under 5 cm, ``Z <drone>=<z> ...`` on the ``z`` command. Reads commands
from stdin: ``start``, ``land`` (fleet-wide Command messages), ``z``.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

from station.config import ZenohSettings, load_fleet
from station.io.bus import ZenohBus
from station.io.security import client_security
from station.messages import (
    Command,
    Setpoint,
    SetpointBatch,
    State,
    StateFrame,
    command_key,
    decode,
    encode,
    new_sender_id,
    setpoint_key,
    state_key,
    worker_setpoints_key,
    worker_states_key,
)

FLEW_M = 0.3
DOWN_M = 0.05


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--fleet", required=True)
    p.add_argument("--connect", required=True)
    args = p.parse_args()
    fleet = load_fleet(args.fleet)
    assert fleet.security is not None
    user = fleet.security.operators[0]
    security = client_security(fleet.security.credentials_file, user, fleet.security.tls)
    settings = ZenohSettings(mode="client", listen=[], connect=[args.connect])
    lock = threading.Lock()
    modes: dict[str, str] = {}
    z: dict[str, float] = {}
    flew: set[str] = set()
    down: set[str] = set()

    def say(line: str) -> None:
        with lock:
            print(line, flush=True)

    def on_setpoint(key: str, payload: bytes) -> None:
        setpoint(decode(Setpoint, payload))

    def on_batch(key: str, payload: bytes) -> None:  # a simulator process's setpoints
        for sp in decode(SetpointBatch, payload).setpoints():
            setpoint(sp)

    def on_frame(key: str, payload: bytes) -> None:  # a simulator process's states
        for s in decode(StateFrame, payload).states():
            state(s)

    def setpoint(sp: Setpoint) -> None:
        if modes.get(sp.drone) != sp.mode:
            modes[sp.drone] = sp.mode
            say(f"MODE {sp.drone} {sp.mode}")

    def on_state(key: str, payload: bytes) -> None:
        state(decode(State, payload))

    def state(s: State) -> None:
        z[s.drone] = s.pos_m[2]
        if s.pos_m[2] > FLEW_M:
            flew.add(s.drone)
        elif s.pos_m[2] < DOWN_M and s.drone in flew and s.drone not in down:
            down.add(s.drone)
            say(f"DOWN {s.drone}")

    sender, seq = new_sender_id(), 0
    with ZenohBus(settings, security) as bus:
        bus.subscribe(setpoint_key(fleet.name, "*"), on_setpoint)
        bus.subscribe(state_key(fleet.name, "*"), on_state)
        bus.subscribe(worker_setpoints_key(fleet.name, "*"), on_batch)
        bus.subscribe(worker_states_key(fleet.name, "*"), on_frame)
        say("READY")
        for line in sys.stdin:
            what = line.strip()
            if what in ("start", "land"):
                seq += 1
                msg = Command(seq=seq, stamp_ns=time.time_ns(), sender=sender, command=what)  # type: ignore[arg-type]
                bus.publish(command_key(fleet.name), encode(msg))
                say(f"SENT {what}")
            elif what == "z":
                say("Z " + " ".join(f"{d}={v:.3f}" for d, v in sorted(z.items())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
