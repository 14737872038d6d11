"""Authentication and access control of the fleet's Zenoh network.

Unit tests check the generated configuration and the credential files; integration tests open
a real router (the station, with ``station_security``) and clients on 127.0.0.1 and try what
an outsider, a worker, an operator and a monitor can do. Zenoh's access control is silent: a
denied message just does not arrive. "Does not arrive" is therefore shown by sending, on the
same session and after the denied message, a sentinel that is allowed, and waiting for the
sentinel: messages of one session reach the router in order, so once the sentinel is in, the
denied message would have been too. No test sleeps a fixed time.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import stat
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from station import messages as m
from station.config import Fleet, TlsSettings, ZenohSettings
from station.errors import ConfigError
from station.io.bus import BusError, ZenohBus, zenoh_config, zenoh_config_dict
from station.io.security import (
    RunCredentials,
    SessionSecurity,
    acl_rules,
    client_security,
    create_run_credentials,
    fleet_credentials,
    join_instructions,
    read_credentials_file,
    remove_run_credentials,
    station_security,
    worker_security,
    write_secret_file,
)

FLEET = "t"
TIMEOUT_S = 5.0
WORKERS = {"sim-cf1": ("cf1", "cf2"), "sim-cf3": ("cf3",)}
ACL_MESSAGES = {
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
}  # fmt: skip  (the kinds Zenoh 1.10 accepts)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def fleet_doc(listen: str, **extra: Any) -> dict[str, Any]:
    return {
        "name": FLEET,
        "zenoh": {"mode": "router", "listen": [listen], "connect_timeout_ms": 1000},
        "mission": {
            "trajectory": {"shape": "circle", "radius_m": 0.5, "altitude_m": 1.0, "period_s": 8}
        },
        "drones": [
            {"kind": "sim", "id": f"cf{i}", "initial_pos_m": [0.5 * i - 1.0, 0.0, 0.0]}
            for i in (1, 2, 3)
        ],
        **extra,
    }


def state(drone: str, seq: int) -> bytes:
    return m.encode(
        m.State(
            seq=seq,
            stamp_ns=seq,
            drone=drone,
            pos_m=(0.0, 0.0, 1.0),
            vel_mps=(0.0, 0.0, 0.0),
            yaw_rad=0.0,
        )  # fmt: skip
    )


def setpoint(drone: str, seq: int) -> bytes:
    return m.encode(
        m.Setpoint(seq=seq, stamp_ns=seq, drone=drone, thrust_mps2=9.81, roll_rad=0.0,
                   pitch_rad=0.0, yawrate_rad_s=0.0, v_mps2=(0.0, 0.0, 0.0), mode="hold")
    )  # fmt: skip


def command(what: str, seq: int = 0) -> bytes:
    return m.encode(m.Command(seq=seq, stamp_ns=seq, command=what))  # type: ignore[arg-type]


class Inbox:
    """Every (key, payload) a subscription or liveliness watch delivered, waitable."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.items: list[tuple[str, Any]] = []

    def __call__(self, key: str, value: Any) -> None:
        with self._cond:
            self.items.append((key, value))
            self._cond.notify_all()

    def keys(self) -> list[str]:
        with self._cond:
            return [k for k, _ in self.items]

    def wait(
        self, predicate: Callable[[list[tuple[str, Any]]], bool], timeout_s: float = TIMEOUT_S
    ) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not predicate(self.items):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def wait_key(self, key: str, timeout_s: float = TIMEOUT_S) -> bool:
        return self.wait(lambda items: any(k == key for k, _ in items), timeout_s)


RETRY_S = 0.05


def keep_sending(send: Callable[[], None], arrived: Callable[[], bool]) -> None:
    """Send until ``arrived()``: a new subscription takes a moment to reach the router.

    ``arrived`` waits on its event for at most ``RETRY_S`` before the next send.
    """
    deadline = time.monotonic() + TIMEOUT_S
    while True:
        send()
        if arrived():
            return
        if time.monotonic() > deadline:
            raise AssertionError("the sentinel never arrived")


# --- unit: generated configuration ------------------------------------------------------------


def test_acl_rules_shape() -> None:
    acl = acl_rules(FLEET, WORKERS)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    ids = [r["id"] for r in acl["rules"]]
    assert len(ids) == len(set(ids))
    for rule in acl["rules"]:
        assert set(rule["messages"]) <= ACL_MESSAGES, rule
        assert rule["permission"] == "allow" and rule["flows"] in (["ingress"], ["egress"])
        assert all(k.startswith("swarm/t/") for k in rule["key_exprs"])
    for policy in acl["policies"]:
        assert set(policy["rules"]) <= set(ids)
    users = {u for s in acl["subjects"] for u in s.get("usernames", [])}
    assert users == {"station", "sim-cf1", "sim-cf3", "operator", "monitor"}

    def allowed(user: str, message: str, flow: str) -> set[str]:
        sids = {s["id"] for s in acl["subjects"] if user in s["usernames"]}
        rids = {r for p in acl["policies"] if set(p["subjects"]) & sids for r in p["rules"]}
        return {
            k
            for r in acl["rules"]
            if r["id"] in rids and message in r["messages"] and flow in r["flows"]
            for k in r["key_exprs"]
        }

    assert allowed("sim-cf3", "put", "ingress") == {
        "swarm/t/cf3/state", "swarm/t/cf3/status", "swarm/t/@worker/sim-cf3/states"}  # fmt: skip
    assert allowed("sim-cf3", "put", "egress") == {
        "swarm/t/cf3/setpoint", "swarm/t/@worker/sim-cf3/setpoints"}  # fmt: skip
    assert allowed("sim-cf3", "liveliness_token", "ingress") == {"swarm/t/@alive/sim-cf3"}
    assert allowed("operator", "put", "ingress") == {"swarm/t/@command"}
    assert allowed("monitor", "put", "ingress") == set()
    assert allowed("monitor", "liveliness_token", "ingress") == set()
    # the station, and the fleet's other routers (which authenticate as the station): the
    # whole namespace both ways, so that routers forward for each other (sharded fleets)
    fleet_keys = {"swarm/t/**", "swarm/t/@command", "swarm/t/@station/**", "swarm/t/@alive/**",
                  "swarm/t/@worker/**"}  # fmt: skip
    for flow in ("ingress", "egress"):
        for message in ("put", "declare_subscriber", "liveliness_token"):
            assert allowed("station", message, flow) == fleet_keys
    # a router that connected to another knows it by its id only (no user name that way)
    peers = acl_rules(FLEET, WORKERS, peer_zids=["ab" * 16])
    (subject,) = [s for s in peers["subjects"] if s["id"] == "peer-routers"]
    assert subject == {"id": "peer-routers", "zids": ["ab" * 16]}
    (policy,) = [p for p in peers["policies"] if p["subjects"] == ["peer-routers"]]
    assert policy["rules"] == ["station-in", "station-out"]


@pytest.mark.parametrize(
    "workers, kw, needle",
    [
        ({"a": ["cf1"], "b": ["cf1"]}, {}, "served by both"),
        ({"station": ["cf1"]}, {}, "both station and worker"),
        ({"a": ["cf1"]}, {"operators": ["a"]}, "both worker and operator"),
        ({"a": ["cf1"]}, {"monitors": ["operator"]}, "both operator and monitor"),
        ({"a/b": ["cf1"]}, {}, "worker user name"),
        ({"a": ["*"]}, {}, "drone id"),
    ],
)
def test_acl_rules_refuse_ambiguous_roles(
    workers: dict[str, list[str]], kw: dict[str, Any], needle: str
) -> None:
    with pytest.raises(ValueError, match=needle):
        acl_rules(FLEET, workers, **kw)


def test_zenoh_accepts_the_generated_router_and_client_configs(tmp_path: Path) -> None:
    fleet = Fleet.model_validate(fleet_doc("tcp/127.0.0.1:7447"))
    creds = create_run_credentials(["station", *WORKERS, "operator", "monitor"], tmp_path / "c")
    sec = station_security(fleet, WORKERS, creds)
    conf = zenoh_config(fleet.zenoh, sec)  # Zenoh parses and checks the whole block
    assert json.loads(conf.get_json("access_control/default_permission")) == "deny"
    assert json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file")) == str(
        creds.dictionary_file
    )
    worker = worker_security(fleet, "sim-cf3", creds.files["sim-cf3"])
    client = zenoh_config_dict(fleet.zenoh.client_of(), worker)
    assert client["transport"]["auth"]["usrpwd"]["user"] == "sim-cf3"
    assert client["transport"]["link"]["tx"]["lease"] == fleet.zenoh.lease_ms  # merged, kept
    assert client["scouting"]["multicast"]["enabled"] is False
    assert "access_control" not in client
    assert zenoh_config_dict(fleet.zenoh) == zenoh_config_dict(fleet.zenoh, None)
    assert "auth" not in zenoh_config_dict(fleet.zenoh)["transport"]


def test_session_security_hides_the_password() -> None:
    sec = SessionSecurity(user="sim", password="very-secret-password")
    assert "very-secret" not in repr(sec) and "sim" in repr(sec)


# --- unit: credential files -------------------------------------------------------------------


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_run_credentials_are_private_and_random(tmp_path: Path) -> None:
    users = ["station", "sim", "operator", "monitor"]
    creds = create_run_credentials(users, tmp_path / "run")
    assert _mode(creds.directory) == 0o700
    assert _mode(creds.dictionary_file) == 0o600
    assert read_credentials_file(creds.dictionary_file) == creds.passwords
    assert set(creds.files) == set(users)
    for user, path in creds.files.items():
        assert _mode(path) == 0o600
        assert read_credentials_file(path) == {user: creds.passwords[user]}
    assert len(set(creds.passwords.values())) == len(users)
    assert all(len(p) >= 32 for p in creds.passwords.values())
    other = create_run_credentials(users)  # default: a fresh temporary directory
    try:
        assert _mode(other.directory) == 0o700
        assert set(other.passwords.values()).isdisjoint(creds.passwords.values())
    finally:
        remove_run_credentials(other)
    assert not other.directory.exists()
    with pytest.raises(FileExistsError):
        create_run_credentials(users, tmp_path / "run")  # never reuses a directory


def test_write_secret_file_never_overwrites_or_follows_links(tmp_path: Path) -> None:
    path = write_secret_file(tmp_path / "s", "a:b\n")
    assert _mode(path) == 0o600 and path.read_text() == "a:b\n"
    with pytest.raises(FileExistsError):
        write_secret_file(path, "x")
    target = tmp_path / "target"
    target.write_text("untouched")
    (tmp_path / "link").symlink_to(target)
    with pytest.raises(FileExistsError):
        write_secret_file(tmp_path / "link", "x")
    assert target.read_text() == "untouched"


def test_fleet_credentials_from_a_credentials_file(tmp_path: Path) -> None:
    cred = tmp_path / "creds"
    cred.write_text("station:station-password\nsim-cf1:worker-password-1\n# no sim-cf3\n")
    cred.chmod(0o600)
    fleet = Fleet.model_validate(fleet_doc("tcp/127.0.0.1:7447", security={
        "credentials_file": str(cred)}))  # fmt: skip
    with pytest.raises(ConfigError) as info:
        fleet_credentials(fleet, WORKERS, tmp_path / "run")
    assert str(cred) in str(info.value) and "sim-cf3" in str(info.value)
    assert "password-1" not in str(info.value)
    cred.write_text(cred.read_text() + "sim-cf3:worker-password-3\nalice:operator-password\n")
    creds = fleet_credentials(fleet, WORKERS, tmp_path / "run2")
    assert set(creds.files) == {"station", "sim-cf1", "sim-cf3"}  # operators keep their own
    assert read_credentials_file(creds.dictionary_file)["alice"] == "operator-password"
    cred.chmod(0o644)
    with pytest.raises(ConfigError, match="chmod 600"):
        fleet_credentials(fleet, WORKERS, tmp_path / "run3")


def test_join_instructions_with_a_credentials_file(tmp_path: Path) -> None:
    cred = tmp_path / "creds"
    cred.write_text("station:station-password\nsim-cf1:worker-password-1\nsim-cf3:worker-pw-0003\n")
    cred.chmod(0o600)
    fleet = Fleet.model_validate(fleet_doc("tcp/127.0.0.1:7447", security={
        "credentials_file": str(cred), "monitors": ["dash"]}))  # fmt: skip
    creds = fleet_credentials(fleet, WORKERS, tmp_path / "run")
    (line,) = join_instructions(fleet, creds)
    assert "operator, dash" in line and str(cred) in line
    assert not list(creds.directory.glob("*.json5"))  # nothing written for them


def test_client_security_picks_the_user(tmp_path: Path) -> None:
    creds = create_run_credentials(["station", "sim"], tmp_path / "run")
    assert client_security(creds.files["sim"]).user == "sim"
    with pytest.raises(ConfigError, match="say which one"):
        client_security(creds.dictionary_file)
    with pytest.raises(ConfigError, match="no password for user 'nobody'"):
        client_security(creds.dictionary_file, "nobody")
    assert client_security(creds.dictionary_file, "station").password == creds.passwords["station"]


# --- integration: a secured router and its clients on 127.0.0.1 ---------------------------------


@dataclass
class Net:
    fleet: Fleet
    creds: RunCredentials
    station: ZenohBus

    def join(self, user: str, password: str | None = None) -> ZenohBus:
        """A client session authenticated as ``user`` (its run password unless given)."""
        sec = SessionSecurity(user=user, password=password or self.creds.password(user))
        return ZenohBus(self.fleet.zenoh.client_of(), sec)


@pytest.fixture
def net(tmp_path: Path) -> Iterator[Net]:
    fleet = Fleet.model_validate(fleet_doc(f"tcp/127.0.0.1:{free_port()}"))
    creds = fleet_credentials(fleet, WORKERS, tmp_path / "run")
    with ZenohBus(fleet.zenoh, station_security(fleet, WORKERS, creds)) as station:
        yield Net(fleet, creds, station)


@pytest.mark.integration
def test_no_or_wrong_credentials_cannot_connect(net: Net) -> None:
    anonymous = net.fleet.zenoh.client_of()
    with pytest.raises(BusError):
        ZenohBus(anonymous).close()
    with pytest.raises(BusError, match="as user 'sim-cf1'.*refused the credentials"):
        net.join("sim-cf1", "not-the-password").close()
    with pytest.raises(BusError):
        net.join("nobody", "some-long-password").close()
    with pytest.raises(BusError):  # another user's password
        net.join("operator", net.creds.password("monitor")).close()
    with net.join("sim-cf1"):
        pass  # the right one does


@pytest.mark.integration
def test_worker_puts_its_own_state_only(net: Net) -> None:
    station, monitor_inbox = Inbox(), Inbox()
    for ke in ("swarm/t/**", m.command_key(FLEET)):
        net.station.subscribe(ke, station)
    with net.join("monitor") as monitor, net.join("sim-cf1") as worker:
        for ke in ("swarm/t/**", m.command_key(FLEET)):
            monitor.subscribe(ke, monitor_inbox)
        own = m.state_key(FLEET, "cf1")
        keep_sending(  # the station and the monitor hear the worker's own state
            lambda: worker.publish(own, state("cf1", 0)),
            lambda: station.wait_key(own, RETRY_S) and monitor_inbox.wait_key(own, RETRY_S),
        )
        forbidden = [
            (m.setpoint_key(FLEET, "cf1"), setpoint("cf1", 10**12)),  # take over its own drone
            (m.setpoint_key(FLEET, "cf3"), setpoint("cf3", 1)),
            (m.command_key(FLEET), command("stop")),
            (m.state_key(FLEET, "cf3"), state("cf3", 1)),  # another worker's drone
            (m.status_key(FLEET, "cf3"), b"{}"),
        ]
        for key, payload in forbidden:
            worker.publish(key, payload)
        sentinel = m.status_key(FLEET, "cf2")  # its own too: allowed, sent last
        worker.publish(sentinel, b"sentinel")
        assert station.wait_key(sentinel) and monitor_inbox.wait_key(sentinel)
        for key, _ in forbidden:
            assert key not in station.keys() and key not in monitor_inbox.keys(), key


def frame(worker: str, drones: tuple[str, ...], seq: int) -> bytes:
    rows = np.zeros((len(drones), 7))
    return m.encode(m.StateFrame(seq=seq, stamp_ns=time.time_ns(), worker=worker, drones=drones,
                                 data=m.pack_rows(rows)))  # fmt: skip


def batch(worker: str, drones: tuple[str, ...], seq: int) -> bytes:
    rows = np.zeros((len(drones), 7))
    return m.encode(m.SetpointBatch(seq=seq, stamp_ns=time.time_ns(), worker=worker,
                                    drones=drones, data=m.pack_rows(rows),
                                    modes="0" * len(drones)))  # fmt: skip


@pytest.mark.integration
def test_worker_puts_its_own_frames_only(net: Net) -> None:
    station, monitor_inbox = Inbox(), Inbox()
    net.station.subscribe(m.worker_states_key(FLEET, "*"), station)
    net.station.subscribe(m.worker_setpoints_key(FLEET, "*"), station)
    with net.join("monitor") as monitor, net.join("sim-cf1") as worker:
        monitor.subscribe("swarm/t/@worker/**", monitor_inbox)
        own = m.worker_states_key(FLEET, "sim-cf1")
        keep_sending(  # the station and the monitor hear the worker's own frames
            lambda: worker.publish(own, frame("sim-cf1", ("cf1", "cf2"), 0)),
            lambda: station.wait_key(own, RETRY_S) and monitor_inbox.wait_key(own, RETRY_S),
        )
        forbidden = [
            (m.worker_states_key(FLEET, "sim-cf3"), frame("sim-cf3", ("cf3",), 1)),
            (m.worker_setpoints_key(FLEET, "sim-cf1"), batch("sim-cf1", ("cf1",), 9)),  # its own
            (m.worker_setpoints_key(FLEET, "sim-cf3"), batch("sim-cf3", ("cf3",), 9)),
        ]
        for key, payload in forbidden:
            worker.publish(key, payload)
        sentinel = m.status_key(FLEET, "cf2")
        worker.publish(sentinel, b"sentinel")
        net.station.subscribe(sentinel, station)
        keep_sending(lambda: worker.publish(sentinel, b"sentinel"),
                     lambda: station.wait_key(sentinel, RETRY_S))  # fmt: skip
        for key, _ in forbidden:
            assert key not in station.keys() and key not in monitor_inbox.keys(), key


@pytest.mark.integration
def test_worker_receives_only_its_own_batches(net: Net) -> None:
    with net.join("sim-cf3") as cf3_worker, net.join("sim-cf1") as cf1_worker:
        inbox3, inbox1 = Inbox(), Inbox()
        cf3_worker.subscribe(m.worker_setpoints_key(FLEET, "sim-cf3"), inbox3)
        cf3_worker.subscribe(m.worker_setpoints_key(FLEET, "sim-cf1"), inbox3)  # refused
        cf3_worker.subscribe(m.worker_setpoints_key(FLEET, "*"), inbox3)  # refused too
        cf1_worker.subscribe(m.worker_setpoints_key(FLEET, "sim-cf1"), inbox1)
        theirs = m.worker_setpoints_key(FLEET, "sim-cf1")
        own = m.worker_setpoints_key(FLEET, "sim-cf3")
        seq = iter(range(10**6))

        def send() -> None:
            n = next(seq)
            net.station.publish(theirs, batch("sim-cf1", ("cf1", "cf2"), n))
            net.station.publish(own, batch("sim-cf3", ("cf3",), n))

        keep_sending(
            send, lambda: inbox3.wait_key(own, RETRY_S) and inbox1.wait_key(theirs, RETRY_S)
        )
        assert set(inbox3.keys()) == {own}
        assert set(inbox1.keys()) == {theirs}


@pytest.mark.integration
def test_subscriptions_declared_after_a_worker_connected_hear_it(net: Net) -> None:
    # A Zenoh client only sends where it knows of a subscriber: the rules must let the router
    # tell publishers of later subscriptions (they did not at first: nothing ever arrived).
    with net.join("sim-cf3") as worker, net.join("operator") as operator:
        key = m.state_key(FLEET, "cf3")
        worker.publish(key, state("cf3", 0))  # connected and publishing, nobody listening yet
        operator.publish(m.command_key(FLEET), command("start"))
        station, station_cmd = Inbox(), Inbox()
        net.station.subscribe(m.state_key(FLEET, "*"), station)
        net.station.subscribe(m.command_key(FLEET), station_cmd)
        keep_sending(lambda: worker.publish(key, state("cf3", 1)),
                     lambda: station.wait_key(key, RETRY_S))  # fmt: skip
        keep_sending(lambda: operator.publish(m.command_key(FLEET), command("land")),
                     lambda: station_cmd.wait_key(m.command_key(FLEET), RETRY_S))  # fmt: skip
        with net.join("monitor") as monitor:
            late = Inbox()
            monitor.subscribe("swarm/t/**", late)
            keep_sending(lambda: worker.publish(key, state("cf3", 2)),
                         lambda: late.wait_key(key, RETRY_S))  # fmt: skip


@pytest.mark.integration
def test_worker_receives_only_its_own_setpoints(net: Net) -> None:
    with net.join("sim-cf3") as cf3_worker, net.join("sim-cf1") as cf1_worker:
        inbox3, inbox1 = Inbox(), Inbox()
        # drones.simproc subscribes with a wildcard: the router still filters per drone
        cf3_worker.subscribe(m.setpoint_key(FLEET, "*"), inbox3)
        cf3_worker.subscribe(m.setpoint_key(FLEET, "cf1"), inbox3)  # refused outright
        cf1_worker.subscribe(m.setpoint_key(FLEET, "cf1"), inbox1)
        theirs, own = m.setpoint_key(FLEET, "cf1"), m.setpoint_key(FLEET, "cf3")
        seq = iter(range(10**6))

        def send() -> None:  # the station's own session: no rule applies to it
            n = next(seq)
            net.station.publish(theirs, setpoint("cf1", n))
            net.station.publish(own, setpoint("cf3", n))

        keep_sending(
            send, lambda: inbox3.wait_key(own, RETRY_S) and inbox1.wait_key(theirs, RETRY_S)
        )
        assert theirs not in inbox3.keys()
        assert set(inbox1.keys()) == {theirs}


@pytest.mark.integration
def test_only_the_station_holds_the_station_token(net: Net) -> None:
    station_watch = Inbox()
    net.station.watch_liveliness(m.worker_alive_key(FLEET, "*"), station_watch)
    with net.join("sim-cf1") as worker:
        worker.declare_token(m.station_alive_key(FLEET, "0bad"))  # impersonation: refused
        worker.declare_token(m.worker_alive_key(FLEET, "sim-cf3"))  # another worker's: refused
        worker.declare_token(m.worker_alive_key(FLEET, "sim-cf1"))  # its own: the sentinel
        assert station_watch.wait_key(m.worker_alive_key(FLEET, "sim-cf1"))
        assert station_watch.keys() == [m.worker_alive_key(FLEET, "sim-cf1")]
        # the station's own token reaches the worker, and the worker's loss reaches the station
        worker_watch = Inbox()
        worker.watch_liveliness(m.station_alive_key(FLEET), worker_watch)
        net.station.declare_token(m.station_alive_key(FLEET, "5a"))
        assert worker_watch.wait(lambda items: (m.station_alive_key(FLEET, "5a"), True) in items)
    assert station_watch.wait(lambda items: (m.worker_alive_key(FLEET, "sim-cf1"), False) in items)


@pytest.mark.integration
def test_operator_commands_reach_the_station(net: Net) -> None:
    station = Inbox()
    net.station.subscribe(m.command_key(FLEET), station)
    net.station.subscribe(m.setpoint_key(FLEET, "*"), station)
    with net.join("operator") as operator:
        operator.publish(m.setpoint_key(FLEET, "cf1"), setpoint("cf1", 1))  # refused
        keep_sending(
            lambda: operator.publish(m.command_key(FLEET), command("land")),
            lambda: station.wait_key(m.command_key(FLEET), RETRY_S),
        )
        assert m.setpoint_key(FLEET, "cf1") not in station.keys()
        # an operator reads everything, like a monitor
        inbox = Inbox()
        operator.subscribe(m.state_key(FLEET, "*"), inbox)
        keep_sending(
            lambda: net.station.publish(m.state_key(FLEET, "cf2"), state("cf2", 0)),
            lambda: inbox.wait_key(m.state_key(FLEET, "cf2"), RETRY_S),
        )


@pytest.mark.integration
def test_monitor_reads_and_cannot_put(net: Net) -> None:
    station = Inbox()
    for ke in ("swarm/t/**", m.command_key(FLEET)):
        net.station.subscribe(ke, station)
    with net.join("monitor") as monitor, net.join("sim-cf3") as worker:
        states = Inbox()
        monitor.subscribe(m.state_key(FLEET, "*"), states)
        keep_sending(
            lambda: worker.publish(m.state_key(FLEET, "cf3"), state("cf3", 0)),
            lambda: states.wait_key(m.state_key(FLEET, "cf3"), RETRY_S),
        )
        forbidden = [
            m.command_key(FLEET), m.setpoint_key(FLEET, "cf1"), m.state_key(FLEET, "cf1"),
            m.status_key(FLEET, "cf2"),
        ]  # fmt: skip
        for key in forbidden:
            monitor.publish(key, b"{}")
        # A monitor may put nothing, so its sentinel is a subscription declared after the puts:
        # once the station's publication reaches it, the router has handled the puts before.
        late = Inbox()
        monitor.subscribe(m.status_key(FLEET, "cf3"), late)
        keep_sending(
            lambda: net.station.publish(m.status_key(FLEET, "cf3"), b"sentinel"),
            lambda: late.wait_key(m.status_key(FLEET, "cf3"), RETRY_S),
        )
        for key in forbidden:
            assert key not in [k for k, v in station.items if v == b"{}"], key


@pytest.mark.integration
def test_an_outside_monitor_joins_with_the_written_config(net: Net) -> None:
    lines = join_instructions(net.fleet, net.creds)
    assert len(lines) == 2 and "monitor.json5" in lines[0] and "operator.json5" in lines[1]
    path = net.creds.directory / "monitor.json5"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    got = threading.Event()
    session = zenoh.open(zenoh.Config.from_file(str(path)))
    try:
        session.declare_subscriber(m.state_key(FLEET, "*"), lambda _s: got.set())
        keep_sending(
            lambda: net.station.publish(m.state_key(FLEET, "cf1"), state("cf1", 0)),
            lambda: got.wait(RETRY_S),
        )
        # a liveliness query (who is alive now?) is answered too
        net.station.declare_token(m.station_alive_key(FLEET, "5a"))
        replies = session.liveliness().get(m.station_alive_key(FLEET), timeout=TIMEOUT_S)
        keys = [str(r.ok.key_expr) for r in replies if r.ok is not None]
        assert keys == [m.station_alive_key(FLEET, "5a")]
    finally:
        session.close()


@pytest.mark.integration
def test_a_real_sim_worker_runs_under_the_rules(net: Net) -> None:
    """drones.simproc's worker, unchanged, on a session authenticated as its worker name."""
    from drones.simproc import SimWorker

    states, status, alive = Inbox(), Inbox(), Inbox()
    net.station.subscribe(m.worker_states_key(FLEET, "*"), states)  # it speaks frames
    net.station.subscribe(m.status_key(FLEET, "*"), status)
    net.station.watch_liveliness(m.worker_alive_key(FLEET, "*"), alive)
    drones = [net.fleet.drone("cf1"), net.fleet.drone("cf2")]
    security = worker_security(net.fleet, "sim-cf1", net.creds.files["sim-cf1"])
    stop = threading.Event()
    token = m.worker_alive_key(FLEET, "sim-cf1")
    with ZenohBus(net.fleet.zenoh.client_of(), security) as bus:
        worker = SimWorker(FLEET, "sim-cf1", drones, bus, state_rate_hz=50.0,
                           physics_substeps=2, seed=0)  # fmt: skip
        thread = threading.Thread(target=worker.run, args=(stop,), daemon=True)
        thread.start()
        try:
            assert alive.wait(lambda items: (token, True) in items)
            assert states.wait_key(m.worker_states_key(FLEET, "sim-cf1"))
            for n in range(20):  # the station's setpoints pass its wildcard subscription
                net.station.publish(m.setpoint_key(FLEET, "cf1"), setpoint("cf1", n))
        finally:
            stop.set()
            thread.join(TIMEOUT_S)
        assert not thread.is_alive()
        assert worker.dropped == 0

    def closed(items: list[tuple[str, Any]]) -> bool:
        return any(
            k == m.status_key(FLEET, "cf1") and m.decode(m.Status, p).link == "closed"
            for k, p in items
        )

    assert status.wait(closed)  # its last word, on its own key, passed the rules too
    assert alive.wait(lambda items: (token, False) in items)


# --- integration: a motion-capture bridge, its drones' radio workers ---------------------------


def mocap_fleet_doc(listen: str) -> dict[str, Any]:
    """cf1, cf2 on radio 0 and cf3 on radio 1 with their poses from the bridge; cf4 on radio 2
    with an onboard estimate (no bridge)."""

    def cf(i: int, radio: int, pose: str) -> dict[str, Any]:
        return {"kind": "crazyflie", "id": f"cf{i}", "pose_source": pose,
                "radio_uri": f"radio://{radio}/80/2M/E7E7E7E70{i}",
                "initial_pos_m": [0.5 * i, 0.0, 0.0]}  # fmt: skip

    return {
        "name": FLEET,
        "zenoh": {"mode": "router", "listen": [listen], "connect_timeout_ms": 1000},
        "mission": {"trajectory": {"shape": "setpoint",
                                   "targets_m": {f"cf{i}": [0.5 * i, 0, 1] for i in (1, 2, 3, 4)}}},
        "mocap": {"system": "mock"},
        "drones": [cf(1, 0, "mocap"), cf(2, 0, "mocap"), cf(3, 1, "mocap"), cf(4, 2, "onboard")],
    }  # fmt: skip


@pytest.fixture
def mocap_net(tmp_path: Path) -> Iterator[Net]:
    from station.topology import plan_workers

    fleet = Fleet.model_validate(mocap_fleet_doc(f"tcp/127.0.0.1:{free_port()}"))
    workers = {w.name: w.drone_ids for w in plan_workers(fleet)}
    assert workers == {"mocap": ("cf1", "cf2", "cf3"), "radio0": ("cf1", "cf2"),
                       "radio1": ("cf3",), "radio2": ("cf4",)}  # fmt: skip
    creds = fleet_credentials(fleet, workers, tmp_path / "run")
    with ZenohBus(fleet.zenoh, station_security(fleet, workers, creds)) as station:
        yield Net(fleet, creds, station)


def posed_frame(worker: str, drones: tuple[str, ...], seq: int, z: float,
                sender: str = "bc") -> bytes:  # fmt: skip
    rows = np.zeros((len(drones), 7))
    rows[:, 2] = z
    return m.encode(m.StateFrame(seq=seq, stamp_ns=time.time_ns(), sender=sender,
                                 worker=worker, drones=drones, data=m.pack_rows(rows)))  # fmt: skip


@pytest.mark.integration
def test_the_bridge_puts_its_own_frames_only(mocap_net: Net) -> None:
    net, station = mocap_net, Inbox()
    for ke in ("swarm/t/**", m.command_key(FLEET), "swarm/t/@worker/**"):
        net.station.subscribe(ke, station)
    with net.join("mocap") as bridge:
        own = m.worker_states_key(FLEET, "mocap")
        keep_sending(lambda: bridge.publish(own, posed_frame("mocap", ("cf1", "cf2", "cf3"), 0,
                                                            1.0)),
                     lambda: station.wait_key(own, RETRY_S))  # fmt: skip
        forbidden = [
            (m.worker_states_key(FLEET, "radio2"), posed_frame("radio2", ("cf4",), 1, 9.0)),
            (m.worker_states_key(FLEET, "radio0"), posed_frame("radio0", ("cf1",), 1, 9.0)),
            (m.worker_setpoints_key(FLEET, "radio0"), batch("radio0", ("cf1", "cf2"), 1)),
            (m.state_key(FLEET, "cf4"), state("cf4", 1)),  # a drone it does not track
            (m.setpoint_key(FLEET, "cf1"), setpoint("cf1", 1)),
            (m.status_key(FLEET, "cf1"), b"{}"),
            (m.command_key(FLEET), command("stop")),
        ]
        for key, payload in forbidden:
            bridge.publish(key, payload)
        sentinel = m.state_key(FLEET, "cf1")  # its drones' per-drone states: allowed
        bridge.publish(sentinel, state("cf1", 2))
        assert station.wait_key(sentinel)
        for key, _ in forbidden:
            assert key not in station.keys(), key


@pytest.mark.integration
def test_radio_workers_read_their_own_batches_and_only_a_bridge_of_their_drones(
    mocap_net: Net,
) -> None:
    """radio0 (cf1, cf2 bridged) and radio1 (cf3 bridged) read the bridge's frames: the
    rules cannot narrow a frame to some drones, so radio1 gets cf1's and cf2's poses too
    (it keeps its own: drones.radio); radio2 (cf4, onboard) gets none of them."""
    net = mocap_net
    inboxes = {w: Inbox() for w in ("radio0", "radio1", "radio2")}
    bridge_key = m.worker_states_key(FLEET, "mocap")
    batch_keys = {w: m.worker_setpoints_key(FLEET, w) for w in inboxes}
    # radio2 publishes on a session of its own: a session hears its own puts locally
    with net.join("mocap") as bridge, net.join("radio0") as r0, net.join("radio1") as r1, \
            net.join("radio2") as r2, net.join("radio2") as r2_out:  # fmt: skip
        sessions = {"radio0": r0, "radio1": r1, "radio2": r2}
        for w, bus in sessions.items():
            # allowed: its own batches; the bridge's frames to radio0 and radio1 only
            for key in [bridge_key, *batch_keys.values()]:
                bus.subscribe(key, inboxes[w])
            for key in (
                m.worker_setpoints_key(FLEET, "*"),
                m.worker_states_key(FLEET, "*"),
                m.worker_states_key(FLEET, "radio2"),
                m.state_key(FLEET, "cf4"),
            ):
                bus.subscribe(key, inboxes[w])  # refused  # fmt: skip
        seq = iter(range(10**6))

        def send() -> None:
            n = next(seq)
            bridge.publish(bridge_key, posed_frame("mocap", ("cf1", "cf2", "cf3"), n, 1.0))
            r2_out.publish(m.worker_states_key(FLEET, "radio2"),
                           posed_frame("radio2", ("cf4",), n, 0.5))  # fmt: skip
            r2_out.publish(m.state_key(FLEET, "cf4"), state("cf4", n))
            for w, key in batch_keys.items():
                net.station.publish(key, batch(w, ("cf1",), n))

        keep_sending(send, lambda: all(
            inboxes[w].wait_key(k, RETRY_S) for w, k in [
                ("radio0", bridge_key), ("radio1", bridge_key), *batch_keys.items()]))  # fmt: skip
        assert set(inboxes["radio0"].keys()) == {batch_keys["radio0"], bridge_key}
        assert set(inboxes["radio1"].keys()) == {batch_keys["radio1"], bridge_key}
        assert set(inboxes["radio2"].keys()) == {batch_keys["radio2"]}


@pytest.mark.integration
def test_only_the_bridge_feeds_the_station_its_drones_states(mocap_net: Net) -> None:
    """The station's real intake behind the rules: a radio worker cannot put a bridged
    drone's State (the rules), its frame of one is refused (the intake knows whose states
    come from the bridge), another radio's frame of it too; the bridge's frame is the state.
    And the routes: cf1, cf2 go to radio0's batch once its token is up, nothing to the
    bridge."""
    import io

    from station.io.console import Console
    from station.runtime.intake import Intake
    from station.topology import plan_workers

    net = mocap_net
    specs = plan_workers(net.fleet)
    ids = [d.id for d in net.fleet.drones]
    heard = Inbox()
    net.station.subscribe(m.state_key(FLEET, "cf1"), heard)
    net.station.subscribe(m.status_key(FLEET, "cf1"), heard)
    intake = Intake(net.station, FLEET, ids, specs, Console(io.StringIO(), live=False),
                    stale_s=5.0, station_id="5a")  # fmt: skip
    try:
        with net.join("mocap") as bridge, net.join("radio0") as r0, net.join("radio2") as r2:
            r0.declare_token(m.worker_alive_key(FLEET, "radio0"))
            seq = iter(range(1, 10**6))

            def send() -> None:
                n = next(seq)
                r0.publish(m.state_key(FLEET, "cf1"), state("cf1", n))  # refused by the rules
                r0.publish(m.worker_states_key(FLEET, "radio0"),
                           posed_frame("radio0", ("cf1",), n, 9.0))  # fmt: skip
                r2.publish(
                    m.worker_states_key(FLEET, "radio2"),  # a sender of its own: the
                    posed_frame("radio2", ("cf1",), n, 9.0, sender="b1"),
                )  # seq passes
                r2.publish(m.worker_states_key(FLEET, "radio2"),
                           posed_frame("radio2", ("cf4",), n, 0.4))  # fmt: skip
                bridge.publish(m.worker_states_key(FLEET, "mocap"),
                               posed_frame("mocap", ("cf1", "cf2", "cf3"), n, 0.2))  # fmt: skip
                r0.publish(m.status_key(FLEET, "cf1"), b"sentinel")  # after its state: allowed

            def arrived() -> bool:
                drops = intake.drops.counts["frame"]
                return (drops >= 2 and intake.states.frames_received >= 2
                        and heard.wait_key(m.status_key(FLEET, "cf1"), RETRY_S))  # fmt: skip

            keep_sending(send, arrived)
            assert m.state_key(FLEET, "cf1") not in heard.keys()
            intake.states.take(0)
            z = intake.states.pos_m[:, 2]
            np.testing.assert_array_equal(z, [0.2, 0.2, 0.2, 0.4])  # never the radios' 9 m
            assert wait_routes(intake, {"radio0": {"cf1": 0, "cf2": 1}, "radio2": {"cf4": 3}})
    finally:
        intake.close()


def wait_routes(intake: Any, want: dict[str, dict[str, int]]) -> bool:
    deadline = time.monotonic() + TIMEOUT_S
    while intake.states.routes != want and time.monotonic() < deadline:
        time.sleep(0.01)
    return bool(intake.states.routes == want)


# --- integration: TLS ---------------------------------------------------------------------------


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def make_tls(directory: Path) -> TlsSettings:
    """A test CA and one certificate for 127.0.0.1 signed by it (openssl command line)."""
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    _openssl("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
             "-subj", "/CN=test-ca", cwd=directory)  # fmt: skip
    _openssl("req", *ec, "-keyout", "key.pem", "-out", "cert.csr", "-subj", "/CN=station",
             cwd=directory)  # fmt: skip
    (directory / "ext.cnf").write_text(
        "subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\n"
        "extendedKeyUsage=serverAuth,clientAuth\n"
    )
    _openssl("x509", "-req", "-in", "cert.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
             "-CAcreateserial", "-out", "cert.pem", "-days", "2", "-extfile", "ext.cnf",
             cwd=directory)  # fmt: skip
    os.chmod(directory / "key.pem", 0o600)
    return TlsSettings(
        ca_file=str(directory / "ca.pem"),
        cert_file=str(directory / "cert.pem"),
        key_file=str(directory / "key.pem"),
    )


@pytest.mark.integration
@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")
def test_mutual_tls_with_credentials(tmp_path: Path) -> None:
    tls = make_tls(tmp_path)
    cred = tmp_path / "creds"
    creds0 = create_run_credentials(["station", *WORKERS, "operator", "monitor"], tmp_path / "r")
    cred.write_text(creds0.dictionary_file.read_text())
    cred.chmod(0o600)
    security = {"credentials_file": str(cred), "tls": tls.model_dump()}
    fleet = Fleet.model_validate(fleet_doc(f"tls/127.0.0.1:{free_port()}", security=security))
    creds = fleet_credentials(fleet, WORKERS, tmp_path / "run")
    with ZenohBus(fleet.zenoh, station_security(fleet, WORKERS, creds)) as station:
        inbox = Inbox()
        station.subscribe(m.state_key(FLEET, "*"), inbox)
        client = fleet.zenoh.client_of()
        with ZenohBus(client, worker_security(fleet, "sim-cf3", creds.files["sim-cf3"])) as w:
            keep_sending(
                lambda: w.publish(m.state_key(FLEET, "cf3"), state("cf3", 0)),
                lambda: inbox.wait_key(m.state_key(FLEET, "cf3"), RETRY_S),
            )
        # the right password but no client certificate: refused by mutual TLS
        no_cert = SessionSecurity(user="sim-cf3", password=creds.password("sim-cf3"))
        with pytest.raises(BusError):
            ZenohBus(client, no_cert).close()
        # a certificate but the wrong password: refused by usrpwd
        wrong = SessionSecurity(user="sim-cf3", password="x" * 20, tls=tls)
        with pytest.raises(BusError):
            ZenohBus(client, wrong).close()


def test_settings_without_security_are_unchanged() -> None:
    s = ZenohSettings(mode="router", listen=["tcp/127.0.0.1:7447"])
    d = zenoh_config_dict(s)
    assert set(d) == {"mode", "scouting", "listen", "connect", "transport"}
    assert set(d["transport"]) == {"link"}  # no auth, no TLS
    assert "access_control" not in d


def test_router_ids_are_valid_zenoh_ids_distinct_per_router_and_secret() -> None:
    import zenoh

    from station.io.security import router_zid

    ids = {router_zid(f"password-{k}", "t", r) for k in range(200) for r in ("a", "b")}
    assert len(ids) == 400  # per password and router name
    for zid in ids:  # 1 in 16 digests starts with a 0, which Zenoh would refuse
        zenoh.Config.from_json5(json.dumps({"id": zid}))
    assert router_zid("p", "t", "a") == router_zid("p", "t", "a")  # every router derives it
    assert router_zid("p", "t", "a") != router_zid("q", "t", "a")  # needs the password
