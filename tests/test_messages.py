"""Wire messages: round trips, rejection of every kind of malformed payload, keys."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from station import messages as m
from station.errors import MessageError

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
vec3 = st.tuples(finite, finite, finite)
name = st.from_regex(r"\A[A-Za-z0-9_-]{1,16}\Z")
nonneg = st.integers(min_value=0, max_value=2**63 - 1)


def _state(**kw: object) -> m.State:
    base: dict[str, object] = dict(
        seq=1, stamp_ns=2, drone="cf1", pos_m=(0.1, 0.2, 0.3), vel_mps=(0.0, 0.0, 0.0), yaw_rad=0.1
    )
    base.update(kw)
    return m.State(**base)  # type: ignore[arg-type]


@given(seq=nonneg, stamp=nonneg, drone=name, pos=vec3, vel=vec3, yaw=finite)
def test_state_round_trip(seq: int, stamp: int, drone: str, pos, vel, yaw: float) -> None:
    msg = m.State(seq=seq, stamp_ns=stamp, drone=drone, pos_m=pos, vel_mps=vel, yaw_rad=yaw)
    assert m.decode(m.State, m.encode(msg)) == msg


@given(
    seq=nonneg,
    drone=name,
    u=st.tuples(finite, finite, finite, finite),
    v=vec3,
    mode=st.sampled_from(list(m.Setpoint.model_fields["mode"].annotation.__args__)),
)
def test_setpoint_round_trip(seq: int, drone: str, u, v, mode: str) -> None:
    msg = m.Setpoint(
        seq=seq,
        stamp_ns=seq,
        drone=drone,
        thrust_mps2=u[0],
        roll_rad=u[1],
        pitch_rad=u[2],
        yawrate_rad_s=u[3],
        v_mps2=v,
        mode=mode,  # type: ignore[arg-type]
    )
    assert m.decode(m.Setpoint, m.encode(msg)) == msg


@given(
    link=st.sampled_from(["connecting", "up", "lost", "closed"]),
    battery=st.none() | finite,
    detail=st.text(max_size=40),
)
def test_status_round_trip(link: str, battery: float | None, detail: str) -> None:
    msg = m.Status(seq=3, stamp_ns=4, drone="cf-2", link=link, battery_v=battery, detail=detail)  # type: ignore[arg-type]
    assert m.decode(m.Status, m.encode(msg)) == msg


@pytest.mark.parametrize("drone", [None, "cf1"])
@pytest.mark.parametrize("command", ["start", "land", "stop"])
def test_command_round_trip(command: str, drone: str | None) -> None:
    msg = m.Command(seq=0, stamp_ns=0, command=command, drone=drone)  # type: ignore[arg-type]
    back = m.decode(m.Command, m.encode(msg))
    assert back == msg and back.drone == drone


def test_defaults_and_numpy_inputs() -> None:
    msg = _state(pos_m=tuple(np.array([1.0, 2.0, 3.0])), yaw_rad=np.float64(0.5))
    assert msg.v == 1
    assert json.loads(m.encode(msg))["pos_m"] == [1.0, 2.0, 3.0]
    assert m.Command(seq=0, stamp_ns=0, command="stop").drone is None
    assert m.Status(seq=0, stamp_ns=0, drone="a", link="up").detail == ""


GOOD = json.loads(m.encode(_state()))


def _with(**changes: object) -> bytes:
    d = dict(GOOD)
    for k, v in changes.items():
        if v is _DROP:
            d.pop(k)
        else:
            d[k] = v
    return json.dumps(d).encode()


_DROP = object()


@pytest.mark.parametrize(
    "payload",
    [
        pytest.param(b"", id="empty"),
        pytest.param(b"{", id="bad-json"),
        pytest.param(b"\xff\xfe\x00", id="not-utf8"),
        pytest.param(b"[1, 2]", id="not-an-object"),
        pytest.param(b"null", id="null"),
        pytest.param(_with(v=2), id="future-version"),
        pytest.param(_with(v=0), id="old-version"),
        pytest.param(_with(v="1"), id="version-as-string"),
        pytest.param(_with(seq=_DROP), id="missing-seq"),
        pytest.param(_with(extra=1), id="extra-field"),
        pytest.param(_with(seq=-1), id="negative-seq"),
        pytest.param(_with(stamp_ns=1.5), id="float-stamp"),
        pytest.param(_with(seq=True), id="bool-seq"),
        pytest.param(_with(yaw_rad="0.1"), id="string-number"),
        pytest.param(_with(pos_m=[1.0, 2.0]), id="short-vector"),
        pytest.param(_with(pos_m=[1.0, 2.0, 3.0, 4.0]), id="long-vector"),
        pytest.param(_with(drone="a/b"), id="drone-with-slash"),
        pytest.param(_with(drone=""), id="empty-drone"),
        pytest.param(_with(drone=None), id="null-drone"),
        pytest.param(m.encode(_state()).replace(b'"yaw_rad":0.1', b'"yaw_rad":NaN'), id="nan"),
        pytest.param(m.encode(_state()).replace(b'"yaw_rad":0.1', b'"yaw_rad":1e999'), id="inf"),
        pytest.param(
            m.encode(_state()).replace(b'"yaw_rad":0.1', b'"yaw_rad":-Infinity'), id="-inf"
        ),
        pytest.param("a str, not bytes", id="str-payload"),
        pytest.param(None, id="none-payload"),
        pytest.param(12, id="int-payload"),
    ],
)
def test_malformed_state_raises_message_error_only(payload: object) -> None:
    with pytest.raises(MessageError) as info:
        m.decode(m.State, payload)  # type: ignore[arg-type]
    assert "State" in str(info.value)


def test_error_names_version_and_field() -> None:
    with pytest.raises(MessageError, match="version"):
        m.decode(m.State, _with(v=7))
    with pytest.raises(MessageError, match="pos_m"):
        m.decode(m.State, _with(pos_m=[1, 2]))


def test_wrong_message_type_is_rejected() -> None:
    with pytest.raises(MessageError):
        m.decode(m.Setpoint, m.encode(_state()))


@pytest.mark.parametrize(
    "field, bad", [("mode", "flying"), ("thrust_mps2", math.nan), ("v_mps2", [0.0, 0.0])]
)
def test_malformed_setpoint(field: str, bad: object) -> None:
    d = json.loads(
        m.encode(
            m.Setpoint(
                seq=0,
                stamp_ns=0,
                drone="cf1",
                thrust_mps2=9.81,
                roll_rad=0.0,
                pitch_rad=0.0,
                yawrate_rad_s=0.0,
                v_mps2=(0.0, 0.0, 0.0),
                mode="hold",
            )
        )
    )
    d[field] = bad
    with pytest.raises(MessageError):
        m.decode(m.Setpoint, json.dumps(d).encode())


def test_status_and_command_reject_bad_literals() -> None:
    with pytest.raises(MessageError):
        m.decode(m.Status, b'{"seq":0,"stamp_ns":0,"drone":"a","link":"flaky"}')
    with pytest.raises(MessageError):
        m.decode(m.Command, b'{"seq":0,"stamp_ns":0,"command":"explode"}')


def test_construction_rejects_non_finite() -> None:
    with pytest.raises(ValueError):
        _state(yaw_rad=math.inf)


def test_keys() -> None:
    assert m.state_key("lab", "cf1") == "swarm/lab/cf1/state"
    assert m.setpoint_key("lab", "cf1") == "swarm/lab/cf1/setpoint"
    assert m.status_key("lab", "cf_1") == "swarm/lab/cf_1/status"
    assert m.state_key("lab", "*") == "swarm/lab/*/state"
    assert m.worker_alive_key("lab", "sim-0") == "swarm/lab/@alive/sim-0"
    assert m.station_alive_key("lab", "ab12") == "swarm/lab/@alive/station/ab12"
    assert m.station_alive_key("lab") == "swarm/lab/@alive/station/*"
    with pytest.raises(ValueError):
        m.station_alive_key("lab", "Not-Hex")
    assert m.command_key("lab") == "swarm/lab/@command"
    assert m.drone_of_key("swarm/lab/cf1/state") == "cf1"
    with pytest.raises(MessageError):
        m.drone_of_key("swarm/lab/@alive/w")


@pytest.mark.parametrize("bad", ["", "a/b", "a b", "*", "**", "@x", "é", "x" * 65, "a$"])
def test_keys_reject_bad_names(bad: str) -> None:
    with pytest.raises(ValueError):
        m.state_key(bad, "cf1")
    with pytest.raises(ValueError):
        m.command_key(bad)
    if bad != "*":
        with pytest.raises(ValueError):
            m.setpoint_key("lab", bad)
        with pytest.raises(ValueError):
            m.worker_alive_key("lab", bad)


def test_worker_cannot_take_the_station_token() -> None:
    with pytest.raises(ValueError, match="reserved"):
        m.worker_alive_key("lab", "station")


def test_json_schemas() -> None:
    schemas = m.json_schemas()
    assert set(schemas) == {"State", "Setpoint", "Status", "Command"}
    state = schemas["State"]
    assert state["additionalProperties"] is False
    assert {"seq", "stamp_ns", "drone", "pos_m", "vel_mps", "yaw_rad"} <= set(state["required"])
    assert json.loads(m.json_schema_bytes(m.Setpoint))["title"] == "Setpoint"
