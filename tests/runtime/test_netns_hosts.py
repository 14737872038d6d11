"""Several machines over Zenoh, as network namespaces joined by veth links to one bridge.

Four "hosts" (Linux network namespaces, each with its own loopback and one address in a
private 10.x subnet; the bridge lives in a fifth namespace, so no traffic leaves them):

    sa  10.77.0.1   shard a's station (cf1, cf2): its router listens on tls/10.77.0.1:7448
    sb  10.77.0.2   shard b's station (cf3, cf4): its router connects to shard a's
    h1  10.77.0.3   station router h1 + the simulator of cf1, cf2 (connects to both shards)
    h2  10.77.0.4   station router h2 + the simulator of cf3, cf4

Between hosts every link is TLS with client certificates (the netconfig rules: nothing
beyond loopback without ``allow_remote`` and TLS), on top of the credentials file. The
mission flies across the hosts (started from shard a's terminal); killing shard a's station
lands cf1 and cf2 only (their simulator on h1 stops hearing setpoints) while cf3 and cf4 fly
on; a fleet-wide land sent on h1 reaches shard b; the two shards' logs replay as one run.

Needs root and ``ip netns`` (skipped with the reason otherwise). The namespaces are made and
deleted here, also on failure; every process is stopped by PID.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from test_integration import REPO, Proc, write_fleet
from test_integration import law_cache as law_cache  # the session's law cache fixture

from station.io.mcap_read import read_metadata

pytestmark = pytest.mark.integration

HOSTS = {"sa": "10.77.0.1", "sb": "10.77.0.2", "h1": "10.77.0.3", "h2": "10.77.0.4"}
PREFIX_LEN = 24
PEER_PORT = 7448  # between hosts, TLS
LOCAL = "tcp/127.0.0.1:7447"  # each host's own loopback: its processes reach its router


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


def netns_unavailable() -> str:
    """Why namespaced hosts cannot be made here ("" when they can)."""
    if shutil.which("ip") is None:
        return "needs the ip command (iproute2)"
    if os.geteuid() != 0:
        return "needs root to create network namespaces"
    probe = f"t12b-probe-{os.getpid()}"
    made = _ip("netns", "add", probe)
    if made.returncode != 0:
        return f"ip netns add failed: {made.stderr.strip()}"
    _ip("netns", "del", probe)
    return ""


class Hosts:
    """The namespaces, bridge and veth links; ``close()`` deletes them (idempotent)."""

    def __init__(self) -> None:
        self.tag = f"{os.getpid() % 100000:05d}"
        self.switch = f"t12b-{self.tag}-sw"
        self.ns = {h: f"t12b-{self.tag}-{h}" for h in HOSTS}
        self.made: list[str] = []

    def run(self, *args: str) -> None:
        r = _ip(*args)
        if r.returncode != 0:
            raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip()}")

    def up(self) -> Hosts:
        try:
            for ns in (self.switch, *self.ns.values()):
                self.run("netns", "add", ns)
                self.made.append(ns)
                self.run("-n", ns, "link", "set", "lo", "up")
            self.run("-n", self.switch, "link", "add", "br0", "type", "bridge")
            self.run("-n", self.switch, "link", "set", "br0", "up")
            for h, ns in self.ns.items():
                inside, outside = f"e{self.tag}{h}", f"b{self.tag}{h}"  # <= 15 characters
                self.run("link", "add", inside, "type", "veth", "peer", "name", outside)
                self.run("link", "set", inside, "netns", ns)
                self.run("link", "set", outside, "netns", self.switch)
                self.run("-n", self.switch, "link", "set", outside, "master", "br0")
                self.run("-n", self.switch, "link", "set", outside, "up")
                self.run("-n", ns, "addr", "add", f"{HOSTS[h]}/{PREFIX_LEN}", "dev", inside)
                self.run("-n", ns, "link", "set", inside, "up")
        except BaseException:
            self.close()
            raise
        return self

    def argv(self, host: str, *argv: str) -> list[str]:
        return ["ip", "netns", "exec", self.ns[host], *argv]

    def close(self) -> None:
        for ns in reversed(self.made):  # deleting a namespace deletes its veth ends
            _ip("netns", "del", ns)
        self.made.clear()


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def make_tls(directory: Path) -> dict[str, str]:
    """A test CA and one certificate naming every host's address (all hosts share it)."""
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    _openssl("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
             "-subj", "/CN=test-ca", cwd=directory)  # fmt: skip
    _openssl("req", *ec, "-keyout", "key.pem", "-out", "cert.csr", "-subj", "/CN=swarm-host",
             cwd=directory)  # fmt: skip
    sans = ",".join(f"IP:{a}" for a in (*HOSTS.values(), "127.0.0.1"))
    (directory / "ext.cnf").write_text(f"subjectAltName={sans}\nbasicConstraints=CA:FALSE\n"
                                       "extendedKeyUsage=serverAuth,clientAuth\n")  # fmt: skip
    _openssl("x509", "-req", "-in", "cert.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
             "-CAcreateserial", "-out", "cert.pem", "-days", "2", "-extfile", "ext.cnf",
             cwd=directory)  # fmt: skip
    os.chmod(directory / "key.pem", 0o600)
    return {"ca_file": "ca.pem", "cert_file": "cert.pem", "key_file": "key.pem"}


def peer(host: str) -> str:
    return f"tls/{HOSTS[host]}:{PEER_PORT}"


def write_hosts_fleet(tmp: Path) -> Path:
    users = ["station", "sim-cf1", "sim-cf3", "operator", "monitor"]
    creds = tmp / "credentials.txt"
    creds.write_text("".join(f"{u}:{u}-password-{os.urandom(8).hex()}\n" for u in users))
    creds.chmod(0o600)
    tls = make_tls(tmp)
    return write_fleet(
        tmp / "fleet.yaml", 7447, laps=4.0,
        security={"credentials_file": "credentials.txt", "tls": tls, "allow_remote": True},
        shards={
            "a": {"drones": ["cf1", "cf2"],
                  "zenoh": {"mode": "router", "listen": [LOCAL, peer("sa")]}},
            "b": {"drones": ["cf3", "cf4"],
                  "zenoh": {"mode": "router", "listen": [LOCAL, peer("sb")],
                            "connect": [peer("sa")]}},
        },
        routers={h: {"mode": "router", "listen": [LOCAL], "connect": [peer("sa"), peer("sb")]}
                 for h in ("h1", "h2")},
    )  # fmt: skip


@pytest.fixture
def hosts():
    why = netns_unavailable()
    if why:
        pytest.skip(why)
    h = Hosts().up()
    yield h
    h.close()


def test_two_shard_hosts_and_two_simulator_hosts_fly_and_a_killed_shard_lands_alone(
    hosts: Hosts, tmp_path: Path, law_cache: Path
) -> None:
    fleet = write_hosts_fleet(tmp_path)
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "STATION_CACHE_DIR": str(law_cache)}
    py = sys.executable
    procs: dict[str, Proc] = {}
    extra_pids: list[int] = []

    def start(name: str, host: str, *argv: str, stdin: bool = False) -> Proc:
        procs[name] = Proc(hosts.argv(host, py, *argv), env, stdin=stdin)
        return procs[name]

    def station(shard: str) -> Proc:
        return start(shard, f"s{shard}", "-m", "station.cli.main", "up", "--fleet", str(fleet),
                     "--shard", shard, "--no-spawn", "--sim-procs", "1", "--state-timeout", "60",
                     "--log-dir", str(tmp_path / f"logs-{shard}"), stdin=True)  # fmt: skip

    try:
        for h in ("h1", "h2"):
            start(h, h, "-m", "station.cli.main", "router", "--fleet", str(fleet), "--name", h,
                  "--sim-procs", "1")  # fmt: skip
        a = station("a")
        a.wait_line(r"^station: fleet itest", 120.0)  # its router listens
        b = station("b")
        b.wait_line(r"^station: fleet itest", 120.0)  # and reached shard a's over TLS
        for h in ("h1", "h2"):
            procs[h].wait_line(rf"^router {h} of fleet itest", 60.0)
        for h, drones, worker in (("h1", "cf1,cf2", "sim-cf1"), ("h2", "cf3,cf4", "sim-cf3")):
            start(f"sim-{h}", h, "-m", "drones.simproc", "--fleet", str(fleet), "--drones",
                  drones, "--worker", worker, "--router", h)  # fmt: skip
        for st in (a, b):
            st.wait_line(r"all 2 drones reported; waiting for start", 90.0)
        for st in (a, b):
            m = re.search(r"recording \S+ \(pid (\d+)\)", st.text)
            if m:
                extra_pids.append(int(m.group(1)))
        op = start("operator", "h1", str(REPO / "tests/runtime/netns_operator.py"), "--fleet",
                   str(fleet), "--connect", LOCAL, stdin=True)  # fmt: skip
        op.wait_line(r"^READY", 30.0)
        for d in ("cf1", "cf2", "cf3", "cf4"):  # both shards' setpoints reach host h1
            op.wait_line(rf"^MODE {d} waiting", 30.0)
        a.send("start")  # typed into shard a's terminal on host sa: fleet-wide
        for d in ("cf1", "cf2", "cf3", "cf4"):
            op.wait_line(rf"^MODE {d} tracking", 30.0)
        a.proc.send_signal(signal.SIGKILL)  # shard a's station dies mid-flight
        for d in ("cf1", "cf2"):
            op.wait_line(rf"^DOWN {d}", 15.0)  # landed by their simulator on h1
        op.send("z")
        _, m = op.wait_line(r"^Z (.*)", 10.0)
        z = {k: float(v) for k, v in (kv.split("=") for kv in m.group(1).split())}
        assert z["cf3"] > 0.4 and z["cf4"] > 0.4, z  # shard b flies on at 0.5 m
        assert not re.search(r"^MODE cf[34] (landing|hold)", op.text, re.M), op.text
        op.send("land")  # fleet-wide, from host h1: reaches shard b on host sb
        for d in ("cf3", "cf4"):
            op.wait_line(rf"^MODE {d} landed", 20.0)
        assert b.wait(40.0) == 0, b.text
        assert "final modes: landed 2" in b.text and "land command (zenoh" in b.text
    finally:
        for p in procs.values():
            if p.proc.poll() is None:
                p.proc.send_signal(signal.SIGTERM)
        for p in procs.values():
            try:
                p.proc.wait(10.0)
            except subprocess.TimeoutExpired:
                p.proc.kill()
            p.close()
        for pid in extra_pids:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
    # both shards' logs (shard a's cut short by the kill) are one run: the same start command
    logs = [next((tmp_path / f"logs-{s}").glob("itest-*.mcap")) for s in ("a", "b")]
    assert read_metadata(logs[1])["shard"]["name"] == "b"
    argv = [py, "-m", "station.cli.main", "replay", *map(str, logs), "--json"]
    rep = subprocess.run(argv, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert rep.returncode == 0, rep.stderr
    summary = json.loads(rep.stdout)
    assert summary["drones"] == ["cf1", "cf2", "cf3", "cf4"]
    assert [s["name"] for s in summary["shards"]] == ["a", "b"]
