"""Which worker processes serve which drones: the one naming rule both sides of the bus use.

The station expects a worker's liveliness token under its name, and a worker started without
``--worker`` names itself by the same rule, so both must agree:

    sim              one simulator process serving every sim drone of the fleet
    sim-<first id>   one of several simulator processes (contiguous groups of drones)
    radio<k>         the cflib worker of Crazyradio ``k`` (``radio`` for non-radio URIs)
    mocap            the motion-capture bridge (``drones.mocap``), when the fleet has a
                     ``mocap`` section: it publishes the states of its Crazyflies, whose radio
                     worker still sends their setpoints
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from station.config import CrazyflieDrone, Fleet, SimDrone

MOCAP_WORKER = "mocap"
"""The motion-capture bridge's name (liveliness token and user)."""

MAX_SIM_PROCS = 4
"""Default number of simulator processes for a fleet of many sim drones."""

MOTORS_CUT_AFTER_S: dict[str, float] = {"sim": 0.6, "radio": 0.6}
"""Station silence after which the station counts a worker's airborne drones as taken over:
the workers (simulator and radio, one policy: ``drones.failsafe``) land them by themselves
after 0.5 s (``RIDE_THROUGH_S``) and ignore the station until they are down, motors off. The
station assumes so only after 0.6 s, 0.1 s of margin for latency and loop jitter: a pause in
between leaves a drone landed by its worker while the station still tracks it (the worker
ignores its airborne setpoints until it sends motors off: safe), whereas the other way round
the station's ``stopped`` (motors off) would reach a drone its worker still flies. After a
longer pause the station never re-lifts such a drone: it is ``stopped``."""


@dataclass(frozen=True)
class WorkerSpec:
    """One worker process: its liveliness name, kind and the drones it serves."""

    name: str
    kind: Literal["sim", "radio", "mocap"]
    drone_ids: tuple[str, ...]


def reads_batches(spec: WorkerSpec) -> bool | None:
    """Whether the station sends ``spec``'s drones their setpoints as ``SetpointBatch``.

    The one routing rule (``station.runtime.intake.StateIntake.routes``):

    * ``False`` for the motion-capture bridge: it publishes states only (frames when it
      serves several drones); its drones' setpoints go to their radio worker;
    * ``True`` for a radio worker serving several drones: it reads its batch key (and the
      per-drone keys as well), so the station routes its drones to batches as soon as its
      liveliness token is up, whatever its drones' pose source (its mocap drones' states
      come from the bridge, not from it);
    * ``None`` (decided by the worker's frames): a simulator process, or a radio worker of
      one drone, gets batches for the drones it sends frames of (a simulator sends frames,
      a single-drone radio worker per-drone States).
    """
    if spec.kind == "mocap":
        return False
    if spec.kind == "radio" and len(spec.drone_ids) > 1:
        return True
    return None


def radio_index(uri: str) -> int | None:
    """The Crazyradio index of a ``radio://<index>/...`` URI, else None."""
    if not uri.startswith("radio://"):
        return None
    head = uri[len("radio://") :].split("/", 1)[0]
    return int(head) if head.isdigit() else None


def sim_worker_name(group: list[str] | tuple[str, ...], single: bool) -> str:
    """``sim`` for the only simulator process, else ``sim-<first drone id>``."""
    return "sim" if single else f"sim-{group[0]}"


def radio_worker_name(index: int | None) -> str:
    """``radio<index>``, or ``radio`` for a drone whose URI names no Crazyradio."""
    return f"radio{index}" if index is not None else "radio"


def plan_workers(fleet: Fleet, sim_procs: int | None = None) -> list[WorkerSpec]:
    """The worker processes of a fleet.

    Sim drones are split into ``sim_procs`` contiguous groups (default: one per drone up to
    ``MAX_SIM_PROCS``, else that many); Crazyflies get one worker per Crazyradio; a fleet with
    a ``mocap`` section gets the bridge, listed *first*: its drones also have a radio worker,
    and whoever maps a drone to one worker kind (``{d: w.kind ...}``) must end on the radio.
    """
    sims = [d.id for d in fleet.drones if isinstance(d, SimDrone)]
    specs: list[WorkerSpec] = []
    bridged = tuple(d.id for d in fleet.mocap_drones)
    if bridged:
        specs.append(WorkerSpec(MOCAP_WORKER, "mocap", bridged))
    if sims:
        k = (
            min(len(sims), MAX_SIM_PROCS)
            if sim_procs is None
            else max(1, min(sim_procs, len(sims)))
        )
        size, extra = divmod(len(sims), k)  # as numpy.array_split: the first groups are longer
        start = 0
        for g in range(k):
            stop = start + size + (1 if g < extra else 0)
            group = tuple(sims[start:stop])
            specs.append(WorkerSpec(sim_worker_name(group, k == 1), "sim", group))
            start = stop
    radios: dict[int | None, list[str]] = {}
    for d in fleet.drones:
        if isinstance(d, CrazyflieDrone):
            radios.setdefault(radio_index(d.radio_uri), []).append(d.id)
    for index, ids in radios.items():
        specs.append(WorkerSpec(radio_worker_name(index), "radio", tuple(ids)))
    return specs
