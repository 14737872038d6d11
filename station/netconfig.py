"""The fleet file's network settings: the Zenoh session, and its security section.

Part of the fleet file (``station.config`` holds the rest and re-exports these names).
"""

from __future__ import annotations

import ipaddress
import os
import re
from typing import Literal, Self

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationInfo,
    field_validator,
    model_validator,
)

from station.messages import Name

ENDPOINT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "unixsock-stream", "ws")
RESERVED_USERS = ("station",)
"""User names with a fixed role: the station itself."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


# --- zenoh --------------------------------------------------------------------------------------


class ZenohSettings(BaseModel):
    """How one process joins the Zenoh network.

    ``lease_ms`` is the transport lease this session announces: a peer that hears nothing from
    it for that long (a frozen or unplugged process) closes the link and its liveliness tokens
    disappear. ``connect_timeout_ms`` bounds how long opening a session waits for its
    ``connect`` endpoints (-1: wait forever); a client that cannot reach its router by then
    fails with ``BusError``. Once connected, a lost link is retried every 200 ms.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Literal["peer", "client", "router"] = "router"
    listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    connect: list[str] = Field(default_factory=list)
    lease_ms: int = Field(default=1000, ge=100, le=600_000)
    connect_timeout_ms: int = Field(default=5000, ge=-1, le=600_000)

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, value: list[str]) -> list[str]:
        for endpoint in value:
            proto, sep, addr = endpoint.partition("/")
            if not sep or proto not in ENDPOINT_PROTOCOLS or not addr:
                raise ValueError(
                    f"endpoint {endpoint!r} is not '<protocol>/<address>' with protocol one of "
                    f"{', '.join(ENDPOINT_PROTOCOLS)} (e.g. 'tcp/127.0.0.1:7447')"
                )
        return value

    @model_validator(mode="after")
    def _client_connects(self) -> Self:
        if self.mode == "client" and not self.connect:
            raise ValueError("a client must have at least one 'connect' endpoint")
        if self.mode == "client" and self.listen:
            raise ValueError("a client cannot 'listen': set listen: [] or use mode peer/router")
        return self

    def client_of(self) -> ZenohSettings:
        """Settings for a worker process that connects as a client to this (router) session.

        A worker runs on the station's machine: when the session also listens on loopback,
        the worker connects there only (never through a remote-facing endpoint).
        """
        if not self.listen:
            raise ValueError("this session listens nowhere: there is nothing to connect to")
        local = [e for e in self.listen if is_loopback_endpoint(e)]
        return ZenohSettings(
            mode="client",
            listen=[],
            connect=local or list(self.listen),
            lease_ms=self.lease_ms,
            connect_timeout_ms=self.connect_timeout_ms,
        )


def is_loopback_endpoint(endpoint: str) -> bool:
    """Whether a Zenoh endpoint can only be reached from this machine.

    ``tcp/127.0.0.1:7447``, ``tls/[::1]:7447``, ``tcp/localhost:7447`` and unix sockets are;
    ``0.0.0.0``, ``[::]``, a LAN address or any other host name are not (a name could resolve
    to anything, so it counts as remote).
    """
    proto, _, addr = endpoint.partition("/")
    if proto == "unixsock-stream":
        return True
    addr = re.split(r"[#?]", addr, maxsplit=1)[0]  # drop Zenoh's endpoint config / metadata
    host = addr.rsplit(":", 1)[0] if ":" in addr else addr
    host = host.strip("[]")
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


# --- security ---------------------------------------------------------------------------------


def _resolve(value: str, info: ValidationInfo) -> str:
    """A path from the fleet file, made absolute against the fleet file's directory."""
    if not value:
        raise ValueError("must be a path to a file")
    base = (info.context or {}).get("base_dir")
    if base is None or os.path.isabs(value):
        return value
    return os.path.normpath(os.path.join(base, value))


class TlsSettings(_Strict):
    """TLS on the fleet's Zenoh links (endpoints ``tls/<host>:<port>``), PEM files.

    Paths are relative to the fleet file. ``key_file`` holds a private key: like the
    credentials file it must not be readable by group or others. With ``mutual`` (default) a
    client must present a certificate signed by ``ca_file`` too, on top of its password.
    """

    ca_file: str = Field(description="CA certificate that signed the certificates")
    cert_file: str = Field(description="this machine's certificate")
    key_file: str = Field(description="its private key (mode 0600)")
    mutual: bool = True

    @field_validator("ca_file", "cert_file", "key_file")
    @classmethod
    def _paths(cls, value: str, info: ValidationInfo) -> str:
        return _resolve(value, info)


class SecuritySettings(_Strict):
    """Who may join the fleet's Zenoh network, and from where.

    Without this section the station still runs authenticated, with credentials made for the
    run (see ``station.io.security``). With it, every process authenticates with a user name
    and password from ``credentials_file`` (lines ``user:password``; ``#`` comments and blank
    lines allowed; the file must not be readable by group or others). User names are roles:

    - ``station``: the station (its session is the router, which admits the others);
    - a worker's name (``sim``, ``sim-<first drone id>``, ``radio<k>``): that worker, which may
      only publish its own drones' state and status and only receives their setpoints;
    - each name in ``operators``: may send commands and read everything;
    - each name in ``monitors``: may only read (dashboards, recorders, replays).

    ``allow_remote: true`` (with ``tls``) lets ``zenoh.listen`` bind beyond loopback.
    """

    credentials_file: str = Field(description="user:password lines, mode 0600")
    tls: TlsSettings | None = None
    allow_remote: bool = False
    operators: list[Name] = Field(default_factory=lambda: ["operator"], max_length=100)
    monitors: list[Name] = Field(default_factory=lambda: ["monitor"], max_length=100)

    @field_validator("credentials_file")
    @classmethod
    def _path(cls, value: str, info: ValidationInfo) -> str:
        return _resolve(value, info)

    @model_validator(mode="after")
    def _distinct_roles(self) -> Self:
        seen: dict[str, str] = {}
        for role, names in (("operators", self.operators), ("monitors", self.monitors)):
            for name in names:
                if name in RESERVED_USERS:
                    raise ValueError(f"{role}: {name!r} is reserved for the station itself")
                if name in seen:
                    raise ValueError(f"{role}: {name!r} is also in {seen[name]}")
                seen[name] = role
        return self


def check_exposure(
    zenoh: ZenohSettings, security: SecuritySettings | None, prefix: str = "zenoh."
) -> None:
    """Refuse endpoints that expose the fleet beyond what ``security`` allows.

    A ``listen`` endpoint beyond loopback needs ``security.allow_remote`` and must be
    ``tls/`` (or ``quic/``) with ``security.tls``; a ``tls/`` endpoint needs ``security.tls``.
    For a fleet file this runs at load time; a command line that builds its own
    ``ZenohSettings`` calls it with ``prefix="--"`` (errors then name ``--listen[i]``).
    Raises ``ValueError`` naming ``<prefix>listen[i]`` (or ``connect[i]``) and the endpoint.
    """
    sec = security
    for i, endpoint in enumerate(zenoh.listen):
        where = f"{prefix}listen[{i}]"
        if endpoint.startswith("tls/") and (sec is None or sec.tls is None):
            raise ValueError(f"{where}: {endpoint!r} is a TLS endpoint: set security.tls")
        if is_loopback_endpoint(endpoint):
            continue
        if sec is None or not sec.allow_remote:
            raise ValueError(
                f"{where}: {endpoint!r} is reachable from other machines; binding beyond "
                "loopback needs a security section with allow_remote: true and tls "
                "(or listen on tcp/127.0.0.1:<port>)"
            )
        if not endpoint.startswith(("tls/", "quic/")) or sec.tls is None:
            raise ValueError(
                f"{where}: {endpoint!r} is reachable from other machines: it must be a "
                "tls/ (or quic/) endpoint with security.tls set, or the fleet's traffic "
                "could be read and altered on the network"
            )
    for i, endpoint in enumerate(zenoh.connect):
        if endpoint.startswith("tls/") and (sec is None or sec.tls is None):
            raise ValueError(
                f"{prefix}connect[{i}]: {endpoint!r} is a TLS endpoint: set security.tls"
            )
