"""Who may join the fleet's Zenoh network and what each one may publish and receive.

Pure functions that build Zenoh configuration fragments (no session is opened here, and this
module does not import zenoh), plus the files that carry credentials to the processes.

Mechanisms (all Zenoh's own, measured with eclipse-zenoh 1.10):

- ``transport/auth/usrpwd``: the router admits only users of its dictionary file; a client
  without credentials or with a wrong password cannot open its session.
- ``access_control``: rules evaluated *by the router*, per authenticated user name (subject),
  on the ingress and egress of each remote face; everything not allowed is denied. Denial is
  silent: the message is just not forwarded. The router's own session (the station) is not a
  remote face, so no rule applies to it: it publishes setpoints and receives everything.
- ``transport/link/tls``: TLS, and mutual TLS, on ``tls/...`` endpoints.

Roles (user names; see ``station.config.SecuritySettings``)::

    station      the station; when its session is the router, rules do not apply to it
    <worker>     puts swarm/<f>/<its drone>/state|status, receives only its drones' setpoints
                 (and the bridge's states of its drones: a radio worker forwards them),
                 liveliness token swarm/<f>/@alive/<worker>, watches swarm/<f>/@alive/station/*
    mocap        the motion-capture bridge: puts swarm/<f>/<its drone>/state only (no status,
                 no setpoint), liveliness token swarm/<f>/@alive/mocap
    operator(s)  puts swarm/<f>/@command; reads everything; queries swarm/<f>/@request and
                 holds a token swarm/<f>/@operator/<id> (station up --interactive)
    monitor(s)   reads everything (states, setpoints, status, commands, liveliness); puts nothing

Seams for the runtime (``station up``) and the workers::

    creds = fleet_credentials(fleet, workers, run_dir)          # RunCredentials, files 0600
    with ZenohBus(fleet.zenoh, station_security(fleet, workers, creds)) as bus: ...
    # each child gets creds.files[worker] (a path), e.g. ``--credentials PATH``, and opens
    with ZenohBus(fleet.zenoh.client_of(), worker_security(fleet, worker, PATH)) as bus: ...
    remove_run_credentials(creds)                               # at exit

where ``workers`` maps each worker name to its drone ids (``plan_workers``).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
import shutil
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from station.config import (
    RESERVED_USERS,
    Fleet,
    TlsSettings,
    ZenohSettings,
)
from station.errors import ConfigError
from station.messages import MAX_PAYLOAD_BYTES, check_name, fleet_prefix
from station.textfiles import read_credentials_file
from station.topology import MOCAP_WORKER

__all__ = [
    "STATION_USER",
    "RunCredentials",
    "SessionSecurity",
    "acl_rules",
    "client_auth_config",
    "client_security",
    "create_run_credentials",
    "fleet_credentials",
    "join_instructions",
    "read_credentials_file",
    "remove_run_credentials",
    "router_auth_config",
    "station_security",
    "tls_config",
    "worker_security",
    "write_client_config",
    "write_secret_file",
]

STATION_USER = RESERVED_USERS[0]
"""The station's user name."""

PASSWORD_BYTES = 24
"""Random bytes per generated password (32 URL-safe characters, over MIN_PASSWORD_CHARS)."""

# Watching liveliness: a subscriber, and a query for the tokens alive now (measured: without
# liveliness_query a get() gets no reply; the replies need no egress "reply" rule).
_READ_ONLY_LIVELINESS = ("declare_liveliness_subscriber", "liveliness_query")


# --- access control ---------------------------------------------------------------------------


def acl_rules(
    fleet_name: str,
    workers: Mapping[str, Sequence[str]],
    *,
    operators: Sequence[str] = ("operator",),
    monitors: Sequence[str] = ("monitor",),
    station: str = STATION_USER,
    bridges: Mapping[str, Sequence[str]] | None = None,
    peer_zids: Sequence[str] = (),
) -> dict[str, Any]:
    """Zenoh's ``access_control`` block for a fleet: deny by default, allow per role.

    Parameters
    ----------
    fleet_name : the fleet's key segment (``swarm/<fleet_name>/...``).
    workers : worker name -> the ids of the drones it serves (``plan_workers``); every drone
        belongs to at most one worker.
    operators, monitors : user names of those roles.
    bridges : motion-capture bridge name -> the drones whose states it publishes (their
        radio worker in ``workers`` still serves them: a drone has one worker and at most one
        bridge).
    station : the station's user name. Its rules only matter when the station's session is
        not the router itself (the router's own session is not checked).

    Key expressions: ``**`` never matches a verbatim ``@`` chunk, so ``swarm/f/**`` covers the
    drones' keys but neither ``@command`` nor ``@alive``: those are listed on their own.
    A multi-drone worker publishes its frames on ``swarm/f/@worker/<worker>/states`` and reads
    its batches on ``swarm/f/@worker/<worker>/setpoints``, its own two keys only; the station
    reads every worker's frames and writes every worker's batches; readers read both.

    A motion-capture bridge puts its drones' per-drone states and its own frame key
    ``swarm/f/@worker/<bridge>/states`` only, and reads nothing. The radio worker of bridged
    drones reads their per-drone states and the bridge's frame key, to forward them as extpos.
    The rules cannot narrow a frame to some of its drones (one key, one payload with all the
    bridge's drones): such a worker receives the poses of *every* drone of that bridge, and
    keeps its own (``drones.radio``). It reads them only; it may no longer put a bridged
    drone's state (its states come from the bridge alone; the station also refuses frames of
    them from any other worker, ``station.runtime.intake``).

    A worker may *declare* a subscriber on ``swarm/<f>/*/setpoint`` (``drones.simproc`` does),
    but the router forwards it only its own drones' setpoints: the egress rule is what keeps
    another worker's setpoints from it. A subscriber declared on another drone's key alone is
    refused at once.

    Every role that publishes is also told of the fleet's subscriptions (egress
    ``declare_subscriber`` on the whole namespace): a Zenoh client sends a put only where it
    knows of a matching subscriber, and a rule allows a declaration only when its key
    expression *includes* the declared one (``swarm/f/*/state`` as the station declares it,
    not just ``swarm/f/cf1/state``). Without this, a subscription declared after a publisher
    connected never hears from it (measured: nothing arrives, with no error).

    ``peer_zids``: the Zenoh ids of the fleet's other routers (``router_zid``). A router that
    *connects* to another learns no user name for it (user-password authentication runs one
    way: the listener checks the connector), so the routers a router reaches are matched by
    their id, which only holders of the station's password can compute.

    Raises ``ValueError`` for a bad name, a drone served by two workers, or one user name in
    two roles.
    """
    p = fleet_prefix(fleet_name)
    roles: dict[str, str] = {}

    def claim(user: str, role: str) -> None:
        check_name(user, f"{role} user name")
        if user in roles:
            raise ValueError(f"user {user!r} cannot be both {roles[user]} and {role}")
        roles[user] = role

    claim(station, "station")
    owner: dict[str, str] = {}
    for worker, drones in workers.items():
        claim(worker, "worker")
        for d in drones:
            check_name(d, "drone id")
            if d in owner:
                raise ValueError(f"drone {d!r} is served by both {owner[d]!r} and {worker!r}")
            owner[d] = worker
    bridged: dict[str, str] = {}
    for bridge, drones in (bridges or {}).items():
        claim(bridge, "bridge")
        for d in drones:
            check_name(d, "drone id")
            if d in bridged:
                raise ValueError(f"drone {d!r} is in both bridges {bridged[d]!r} and {bridge!r}")
            bridged[d] = bridge
    for user in operators:
        claim(user, "operator")
    for user in monitors:
        claim(user, "monitor")

    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []

    def allow(rule_id: str, messages: Iterable[str], flow: str, keys: Iterable[str]) -> str:
        rules.append(
            {
                "id": rule_id,
                "messages": list(messages),
                "flows": [flow],
                "permission": "allow",
                "key_exprs": list(keys),
            }
        )
        return rule_id

    def subject(subject_id: str, users: Sequence[str], rule_ids: list[str]) -> None:
        if not users:
            return
        subjects.append({"id": subject_id, "usernames": list(users)})
        policies.append({"rules": rule_ids, "subjects": [subject_id]})

    stations = f"{p}/@alive/station/*"  # one token per station session (its sender id)
    shards = f"{p}/@alive/shard/*/*"  # a sharded station's: @alive/shard/<shard>/<its id>
    alive_all = [f"{p}/@alive/*", stations, shards]
    command = f"{p}/@command"
    # multi-drone workers' frames and batches: @worker/<worker>/states | setpoints
    everything = [f"{p}/**", command, f"{p}/@station/**", f"{p}/@worker/**"]
    announce = allow("announce-subscribers", ["declare_subscriber"], "egress", everything)

    # The station, and every other router of the fleet (the routers of a sharded or
    # multi-machine fleet authenticate to each other as the station): everything in the
    # fleet's namespace, both ways. Each router applies the rules below to its own clients.
    # (station up --interactive runs only where the station's session is the router, which no
    # rule applies to: the request queryable and the operators' tokens need no station rule)
    fleet_keys = [*everything, f"{p}/@alive/**"]
    every_message = ["put", "declare_subscriber", "liveliness_token",
                     "declare_liveliness_subscriber", "liveliness_query"]  # fmt: skip
    station_rules = [
        allow("station-in", every_message, "ingress", fleet_keys),
        allow("station-out", every_message, "egress", fleet_keys),
    ]
    subject("station", [station], station_rules)
    if peer_zids:
        subjects.append({"id": "peer-routers", "zids": list(peer_zids)})
        policies.append({"rules": list(station_rules), "subjects": ["peer-routers"]})

    # Each worker: its own drones only.
    for worker, drones in workers.items():
        own = list(drones)
        sid = f"worker-{worker}"
        ids = [allow(f"{sid}-token", ["liveliness_token"], "ingress", [f"{p}/@alive/{worker}"])]
        if own:
            ids += [
                allow(
                    f"{sid}-put",
                    ["put"],
                    "ingress",
                    [f"{p}/{d}/state" for d in own if d not in bridged]
                    + [f"{p}/{d}/status" for d in own]
                    + [f"{p}/@worker/{worker}/states"],
                ),
                allow(
                    f"{sid}-subscribe",
                    ["declare_subscriber"],
                    "ingress",
                    [f"{p}/{d}/setpoint" for d in own]
                    + [f"{p}/*/setpoint", f"{p}/@worker/{worker}/setpoints"],
                ),
                allow(
                    f"{sid}-receive",
                    ["put"],
                    "egress",
                    [f"{p}/{d}/setpoint" for d in own] + [f"{p}/@worker/{worker}/setpoints"],
                ),
            ]
        states = [f"{p}/{d}/state" for d in own if d in bridged]  # from the bridge, to forward
        states += [f"{p}/@worker/{b}/states" for b in sorted({bridged[d] for d in own
                                                               if d in bridged})]  # fmt: skip
        if states:
            ids += [
                allow(f"{sid}-states", ["declare_subscriber"], "ingress", states),
                allow(f"{sid}-bridged", ["put"], "egress", states),
            ]
        ids += [
            allow(
                f"{sid}-watch",
                ["declare_liveliness_subscriber"],
                "ingress",
                [stations, shards],
            ),
            allow(f"{sid}-station", ["liveliness_token"], "egress", [stations, shards]),
            announce,
        ]
        subject(sid, [worker], ids)

    # Each motion-capture bridge: its drones' states out, nothing in.
    for bridge, drones in (bridges or {}).items():
        sid = f"bridge-{bridge}"
        ids = [allow(f"{sid}-token", ["liveliness_token"], "ingress", [f"{p}/@alive/{bridge}"])]
        if drones:
            puts = [f"{p}/{d}/state" for d in drones] + [f"{p}/@worker/{bridge}/states"]
            ids.append(allow(f"{sid}-put", ["put"], "ingress", puts))
        subject(sid, [bridge], [*ids, announce])

    # Readers: everything in, nothing out; operators may also send commands.
    read = [
        allow("read-subscribe", ["declare_subscriber"], "ingress", everything),
        allow("read-receive", ["put"], "egress", everything),
        allow("read-watch", _READ_ONLY_LIVELINESS, "ingress", alive_all),
        allow("read-tokens", ["liveliness_token"], "egress", alive_all),
    ]
    send = allow("operator-command", ["put"], "ingress", [command])
    # Scripting the fleet (station up --interactive): only operators may query the station's
    # request queryable and hold an operator token; the station watches those tokens.
    request, operator_tokens = f"{p}/@request", f"{p}/@operator/*"
    scripting = [
        allow("operator-request", ["query"], "ingress", [request]),
        allow("operator-answer", ["reply", "declare_queryable"], "egress", [request]),
        allow("operator-token", ["liveliness_token"], "ingress", [operator_tokens]),
    ]
    subject("operators", list(operators), [send, announce, *read, *scripting])
    subject("monitors", list(monitors), list(read))

    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


# --- configuration fragments ------------------------------------------------------------------


def router_auth_config(
    dictionary_file: str | os.PathLike[str], user: str | None = None, password: str | None = None
) -> dict[str, Any]:
    """``transport/auth/usrpwd`` of a router that admits the users of ``dictionary_file``.

    ``user``/``password`` are what this router presents when it connects to other routers.
    """
    usrpwd: dict[str, Any] = {"dictionary_file": os.fspath(dictionary_file)}
    if user is not None and password is not None:
        usrpwd.update(user=user, password=password)
    return {"transport": {"auth": {"usrpwd": usrpwd}}}


def client_auth_config(user: str, password: str) -> dict[str, Any]:
    """``transport/auth/usrpwd`` of a client that authenticates as ``user``."""
    return {"transport": {"auth": {"usrpwd": {"user": user, "password": password}}}}


def tls_config(tls: TlsSettings) -> dict[str, Any]:
    """``transport/link/tls`` for ``tls/...`` endpoints, for listening and connecting alike.

    The same certificate serves both sides (a machine's own processes share it): a router
    listens with it, a client presents it with mutual TLS. Names are verified on connect.
    """
    return {
        "transport": {
            "link": {
                "tls": {
                    "root_ca_certificate": tls.ca_file,
                    "listen_certificate": tls.cert_file,
                    "listen_private_key": tls.key_file,
                    "connect_certificate": tls.cert_file,
                    "connect_private_key": tls.key_file,
                    "enable_mtls": tls.mutual,
                    "verify_name_on_connect": True,
                }
            }
        }
    }


def merge_config(base: dict[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``extra`` merged in, recursively (``extra`` wins on leaves); no mutation."""
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = merge_config(out[key], value)
        else:
            out[key] = value
    return out


@dataclass(frozen=True)
class SessionSecurity:
    """What one session adds to its Zenoh configuration: who it is, and, for the router, whom
    it admits (``dictionary_file``) and what they may do (``access_control``).

    The password is kept out of ``repr`` (it would end up in logs).
    """

    user: str
    password: str = field(repr=False)
    dictionary_file: str | None = None
    access_control: dict[str, Any] | None = field(default=None, repr=False)
    tls: TlsSettings | None = None
    zid: str | None = None
    """The session's Zenoh id (a router of a sharded fleet: ``router_zid``); None: random."""

    def config_fragment(self) -> dict[str, Any]:
        """The fragment ``station.io.bus.zenoh_config_dict`` merges into a session's config."""
        if self.dictionary_file is not None:
            out = router_auth_config(self.dictionary_file, self.user, self.password)
        else:
            out = client_auth_config(self.user, self.password)
        if self.zid is not None:
            out["id"] = self.zid
        if self.access_control is not None:
            out["access_control"] = self.access_control
        if self.tls is not None:
            out = merge_config(out, tls_config(self.tls))
        return out


# --- credential files -------------------------------------------------------------------------


def write_secret_file(path: str | os.PathLike[str], text: str) -> Path:
    """Create ``path`` with ``text``, readable and writable by its owner only (0600).

    The file must not exist (``O_EXCL``: an existing file or a planted symlink is an error,
    never overwritten or followed). Raises ``FileExistsError`` / ``OSError``.
    """
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
    fd = os.open(path, flags | getattr(os, "O_CLOEXEC", 0), 0o600)
    try:
        os.fchmod(fd, 0o600)  # the umask could only remove bits, but say it explicitly
        data = text.encode("utf-8")
        while data:
            data = data[os.write(fd, data) :]
    finally:
        os.close(fd)
    return Path(path)


def _credential_line(user: str, password: str) -> str:
    return f"{user}:{password}\n"


@dataclass(frozen=True)
class RunCredentials:
    """Credentials of one run, in a private directory (0700) of files (0600).

    ``dictionary_file``: every user (what the router admits). ``files[user]``: that user's
    line only, to hand to the process that runs as ``user`` (a path on its command line).
    """

    directory: Path
    dictionary_file: Path
    files: Mapping[str, Path]
    passwords: Mapping[str, str] = field(repr=False)

    def password(self, user: str) -> str:
        return self.passwords[user]


def _private_directory(directory: str | os.PathLike[str] | None, prefix: str) -> Path:
    if directory is None:
        return Path(tempfile.mkdtemp(prefix=prefix))  # mode 0700, a fresh name
    path = Path(directory)
    path.mkdir(mode=0o700, parents=False, exist_ok=False)
    path.chmod(0o700)
    return path


def _write_run_credentials(
    passwords: Mapping[str, str], file_users: Iterable[str], directory: Path
) -> RunCredentials:
    dictionary = write_secret_file(
        directory / "dictionary.txt", "".join(_credential_line(u, p) for u, p in passwords.items())
    )
    files = {
        u: write_secret_file(directory / f"{u}.credentials", _credential_line(u, passwords[u]))
        for u in file_users
    }
    return RunCredentials(directory, dictionary, files, dict(passwords))


def create_run_credentials(
    users: Iterable[str], directory: str | os.PathLike[str] | None = None
) -> RunCredentials:
    """New random passwords (``secrets``) for ``users``, written to a new private directory.

    ``directory``: where (it must not exist yet); default a fresh ``tempfile.mkdtemp``.
    """
    names = [check_name(u, "user name") for u in users]
    if len(set(names)) != len(names):
        raise ValueError(f"user names given twice: {names}")
    passwords = {u: secrets.token_urlsafe(PASSWORD_BYTES) for u in names}
    return _write_run_credentials(passwords, names, _private_directory(directory, "station-creds-"))


def open_run_credentials(directory: str | os.PathLike[str]) -> RunCredentials:
    """The credentials another process of the same run wrote (``station up`` of a sharded
    fleet hands its shards one directory). The directory must be private (no group or other
    access); ``ConfigError`` naming it otherwise."""
    path = Path(directory)
    try:
        mode = path.stat().st_mode
    except OSError as exc:
        raise ConfigError(f"{path}: run credentials: {exc.strerror}") from None
    if mode & 0o077:
        raise ConfigError(f"{path}: run credentials: the directory is open to others "
                          f"(mode {mode & 0o777:o}); it must be 0700")  # fmt: skip
    passwords = read_credentials_file(path / "dictionary.txt")
    files = {u: path / f"{u}.credentials" for u in passwords
             if (path / f"{u}.credentials").exists()}  # fmt: skip
    return RunCredentials(path, path / "dictionary.txt", files, dict(passwords))


def remove_run_credentials(creds: RunCredentials) -> None:
    """Delete a run's credential directory (at the end of the run)."""
    shutil.rmtree(creds.directory, ignore_errors=True)


def _roles(fleet: Fleet) -> tuple[list[str], list[str]]:
    if fleet.security is None:
        return ["operator"], ["monitor"]
    return list(fleet.security.operators), list(fleet.security.monitors)


def fleet_credentials(
    fleet: Fleet,
    workers: Mapping[str, Sequence[str]],
    directory: str | os.PathLike[str] | None = None,
) -> RunCredentials:
    """The credentials ``station up`` runs with, in a new private directory.

    Without a ``security`` section: fresh random passwords for the station, every worker and
    the default ``operator`` and ``monitor`` (whose files let an outside process join).
    With one: the passwords of its credentials file, which must list the station and every
    worker (``ConfigError`` naming the file and the missing users otherwise); files are
    written for the station and the workers only (operators and monitors have theirs).
    """
    operators, monitors = _roles(fleet)
    needed = [STATION_USER, *workers]
    if fleet.security is None:
        return create_run_credentials([*needed, *operators, *monitors], directory)
    source = fleet.security.credentials_file
    passwords = read_credentials_file(source)
    missing = [u for u in needed if u not in passwords]
    if missing:
        raise ConfigError(
            f"{source}: no password for {', '.join(missing)} (the station and every worker of "
            f"this run need one: {', '.join(needed)})"
        )
    return _write_run_credentials(
        passwords, needed, _private_directory(directory, "station-creds-")
    )


# --- sessions ---------------------------------------------------------------------------------


def router_names(fleet: Fleet) -> list[str]:
    """The fleet's routers: its shards' and its ``routers`` (none for a fleet of one station)."""
    return [*(fleet.shards or {}), *fleet.routers]


def router_zid(station_password: str, fleet_name: str, router: str) -> str:
    """The Zenoh id of one router of a fleet (32 hex digits), derived from the station's
    password: the other routers recognize it, a worker or operator cannot compute it.

    It starts with ``1``: Zenoh refuses an id with a leading 0 ("Leading 0s are not valid").
    """
    mac = hmac.new(station_password.encode(), f"zenoh-router/{fleet_name}/{router}".encode(),
                   hashlib.sha256)  # fmt: skip
    return "1" + mac.hexdigest()[:31]


def station_security(
    fleet: Fleet,
    workers: Mapping[str, Sequence[str]],
    creds: RunCredentials,
    router: str | None = None,
) -> SessionSecurity:
    """The station's (router's) session: admits ``creds``' users, enforces ``acl_rules``.

    ``router``: this session's name among the fleet's routers (a shard's or a ``routers``
    entry's): it then takes its ``router_zid`` and trusts the fleet's other routers.
    """
    operators, monitors = _roles(fleet)
    # the bridge is planned as a worker (topology.plan_workers) but serves no setpoints
    bridges = {k: v for k, v in workers.items() if k == MOCAP_WORKER}
    workers = {k: v for k, v in workers.items() if k != MOCAP_WORKER}
    password = creds.password(STATION_USER)
    peers = [router_zid(password, fleet.name, r) for r in router_names(fleet) if r != router]
    try:
        acl = acl_rules(
            fleet.name, workers, operators=operators, monitors=monitors, bridges=bridges,
            peer_zids=peers if router is not None else (),
        )  # fmt: skip
    except ValueError as exc:
        raise ConfigError(f"{fleet.source_path or fleet.name}: security: {exc}") from None
    return SessionSecurity(
        user=STATION_USER,
        password=password,
        dictionary_file=str(creds.dictionary_file),
        access_control=acl,
        tls=fleet.security.tls if fleet.security is not None else None,
        zid=router_zid(password, fleet.name, router) if router is not None else None,
    )


def client_security(
    credentials_file: str | os.PathLike[str],
    user: str | None = None,
    tls: TlsSettings | None = None,
) -> SessionSecurity:
    """A client session authenticating with a line of ``credentials_file``.

    ``user``: which line (default: the file's only one). Raises ``ConfigError`` naming the
    file when it is readable by others, malformed, or has no (single) such user.
    """
    source = os.fspath(credentials_file)
    passwords = read_credentials_file(source)
    if user is None:
        if len(passwords) != 1:
            raise ConfigError(f"{source}: {len(passwords)} users: say which one to use")
        user = next(iter(passwords))
    if user not in passwords:
        raise ConfigError(f"{source}: no password for user {user!r}")
    return SessionSecurity(user=user, password=passwords[user], tls=tls)


def worker_security(
    fleet: Fleet, worker: str, credentials_file: str | os.PathLike[str]
) -> SessionSecurity:
    """A worker's client session: user ``worker`` from the file the station handed it."""
    tls = fleet.security.tls if fleet.security is not None else None
    return client_security(credentials_file, worker, tls)


def worker_session_security(
    fleet: Fleet, worker: str, credentials_file: str | os.PathLike[str] | None
) -> SessionSecurity | None:
    """What a worker process authenticates with: the file ``station up`` handed it
    (``--credentials``), else the fleet's own credentials file, else nothing (an
    unauthenticated client: every router of ``station up`` refuses it)."""
    if credentials_file is not None:
        return worker_security(fleet, worker, credentials_file)
    if fleet.security is not None:
        return worker_security(fleet, worker, fleet.security.credentials_file)
    return None


MAX_MESSAGE_BYTES = 2 * MAX_PAYLOAD_BYTES
"""Largest message a session's transport reassembles (larger ones are dropped by Zenoh)."""


# --- the whole session configuration ---------------------------------------------------------


def zenoh_config_dict(
    settings: ZenohSettings, security: SessionSecurity | None = None
) -> dict[str, Any]:
    """The Zenoh configuration for ``settings``, as the JSON object given to Zenoh.

    ``security`` (``station.io.security``): credentials, and for the router the users it
    admits and their access rules, merged in. Without it the session asks for nothing and
    presents nothing: that is for tests and tools; the station and its workers are to pass
    ``station_security(...)`` / ``worker_security(...)``.
    """
    base = {
        "mode": settings.mode,
        # Multicast scouting would send traffic off the machine; gossip would make sessions
        # discover each other beyond the endpoints we list. Both off, always.
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "listen": {"endpoints": list(settings.listen)},
        "connect": {
            "endpoints": list(settings.connect),
            "timeout_ms": settings.connect_timeout_ms,
            # Zenoh's default backoff (1 s doubling to 4 s) makes a reconnect take seconds.
            "retry": {"period_init_ms": 200, "period_max_ms": 200, "period_increase_factor": 1.0},
        },
        "transport": {
            "link": {
                "tx": {"lease": settings.lease_ms},
                "rx": {"max_message_size": MAX_MESSAGE_BYTES},
            }
        },
    }
    return base if security is None else merge_config(base, security.config_fragment())


# --- outside processes ------------------------------------------------------------------------


def write_client_config(
    path: str | os.PathLike[str], settings: ZenohSettings, security: SessionSecurity
) -> Path:
    """Write a complete Zenoh client configuration (JSON, mode 0600) for an outside process.

    Any Zenoh program can load it: ``zenoh.Config.from_file(path)`` in Python, ``-c path`` for
    the Zenoh command-line tools. Scouting is off in it, as in every session of the station.
    """
    conf = zenoh_config_dict(settings.client_of(), security)
    return write_secret_file(path, json.dumps(conf, indent=2) + "\n")


def join_instructions(fleet: Fleet, creds: RunCredentials) -> list[str]:
    """How an outside process joins this run: one line per monitor and operator user.

    For each such user with a credentials file in ``creds`` (per-run credentials), a client
    configuration ``<user>.json5`` (0600) is written next to it; the line names both. With a
    ``security`` section, operators and monitors have their own credentials: one line says so.
    """
    operators, monitors = _roles(fleet)
    tls = fleet.security.tls if fleet.security is not None else None
    if fleet.security is not None:
        return [
            f"join as one of {', '.join(operators + monitors) or '(no operator or monitor)'} "
            f"with its line of {fleet.security.credentials_file}: "
            "station.io.security.client_security(FILE, USER) for a ZenohBus"
        ]
    lines = []
    for user, role in [(u, "read-only") for u in monitors] + [
        (u, "may send commands") for u in operators
    ]:
        if user not in creds.files:
            continue
        path = creds.directory / f"{user}.json5"
        if not path.exists():
            try:
                write_client_config(path, fleet.zenoh,
                                    client_security(creds.files[user], user, tls))  # fmt: skip
            except FileExistsError:
                # the shards of one `station up` share the directory: another one wrote it
                # between the check and the write (a symlink planted there is still refused)
                if path.is_symlink() or not path.is_file():
                    raise
        lines.append(
            f"join as {user} ({role}): zenoh.open(zenoh.Config.from_file('{path}')), or "
            f"credentials {creds.files[user]} (user:password)"
        )
    return lines
