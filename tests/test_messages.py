"""Wire messages: round trips, rejection of every kind of malformed payload, keys."""

from __future__ import annotations

import copy
import json
import math
import pickle

import numpy as np
import pydantic
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from station import messages as m
from station.errors import MessageError
from station.io.bus import MemoryBus

FLEET_T = "t"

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
    assert set(schemas) == {"State", "Setpoint", "Status", "Command", "StateFrame", "SetpointBatch"}
    state = schemas["State"]
    assert state["additionalProperties"] is False
    assert {"seq", "stamp_ns", "drone", "pos_m", "vel_mps", "yaw_rad"} <= set(state["required"])
    assert json.loads(m.json_schema_bytes(m.Setpoint))["title"] == "Setpoint"


# --- property tests: any bytes, any JSON, edge values -----------------------------------------
#
# Every key of the fleet's namespace carries one of these types, and anyone who can publish on a
# key can send anything: ``decode`` must return a valid message or raise MessageError, for every
# input, and an accepted message must be inside every bound.

_VALID: dict[type[m._Message], dict[str, object]] = {
    m.State: json.loads(m.encode(_state())),
    m.Setpoint: {
        "v": 1, "seq": 0, "stamp_ns": 0, "drone": "cf1", "thrust_mps2": 9.81, "roll_rad": 0.0,
        "pitch_rad": 0.0, "yawrate_rad_s": 0.0, "v_mps2": [0.0, 0.0, 0.0], "mode": "hold",
    },
    m.Status: {"v": 1, "seq": 0, "stamp_ns": 0, "drone": "cf1", "link": "up", "battery_v": 3.7},
    m.Command: {"v": 1, "seq": 0, "stamp_ns": 0, "command": "stop", "drone": None},
    m.StateFrame: {"v": 1, "seq": 0, "stamp_ns": 0, "worker": "sim", "drones": ["cf1", "cf2"],
                   "data": m.pack_rows(np.arange(14.0).reshape(2, 7))},
    m.SetpointBatch: {"v": 1, "seq": 0, "stamp_ns": 0, "worker": "sim", "drones": ["cf1"],
                      "data": m.pack_rows(np.ones((1, 7))), "modes": "2"},
}  # fmt: skip

message_type = st.sampled_from(m.MESSAGE_TYPES)
edge_int = st.sampled_from([-1, 0, 1, 2**31, 2**53 + 1, 2**63 - 1, 2**63, 2**64, 10**30, -(2**63)])
edge_float = st.sampled_from(
    [math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, -0.0, 1.7976931348623157e308]
)
json_scalar = st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=50)
json_value = st.recursive(
    json_scalar | edge_int | edge_float,
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=10), inner),
    max_leaves=20,
)
_PROPERTY = settings(deadline=None, max_examples=150, suppress_health_check=[HealthCheck.too_slow])


def _check_decoded(cls: type[m._Message], payload: bytes) -> None:
    """``decode`` either raises MessageError or returns a message inside every bound."""
    try:
        msg = m.decode(cls, payload)
    except MessageError:
        return
    assert isinstance(msg, cls)
    assert 0 <= msg.seq <= m.MAX_INT and 0 <= msg.stamp_ns <= m.MAX_INT
    for value in msg.model_dump().values():
        for x in value if isinstance(value, (tuple, list)) else [value]:
            if isinstance(x, float):
                assert math.isfinite(x)
    assert m.decode(cls, m.encode(msg)) == msg  # what was accepted survives a round trip


@_PROPERTY
@given(cls=message_type, payload=st.binary(max_size=512))
def test_decode_any_bytes(cls: type[m._Message], payload: bytes) -> None:
    _check_decoded(cls, payload)


@_PROPERTY
@given(cls=message_type, doc=json_value)
def test_decode_any_json(cls: type[m._Message], doc: object) -> None:
    _check_decoded(cls, json.dumps(doc).encode())


@_PROPERTY
@given(cls=message_type, data=st.data())
def test_decode_valid_message_with_one_field_replaced(
    cls: type[m._Message], data: st.DataObject
) -> None:
    doc = dict(_VALID[cls])
    field = data.draw(st.sampled_from(sorted(doc)))
    doc[field] = data.draw(edge_int | edge_float | json_value | st.text(min_size=1000))
    _check_decoded(cls, json.dumps(doc).encode())


@pytest.mark.parametrize("cls", m.MESSAGE_TYPES, ids=lambda c: c.__name__)
@pytest.mark.parametrize("field", ["seq", "stamp_ns"])
@pytest.mark.parametrize("value", [-1, -(2**63), 2**63, 2**64, 10**30])
def test_integers_out_of_int64_are_refused(cls: type[m._Message], field: str, value: int) -> None:
    doc = dict(_VALID[cls], **{field: value})
    with pytest.raises(MessageError, match=field):
        m.decode(cls, json.dumps(doc).encode())


@pytest.mark.parametrize("cls", m.MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_integer_edges_that_are_valid(cls: type[m._Message]) -> None:
    doc = dict(_VALID[cls], seq=m.MAX_INT, stamp_ns=m.MAX_INT)
    msg = m.decode(cls, json.dumps(doc).encode())
    assert msg.seq == msg.stamp_ns == 2**63 - 1
    with pytest.raises(ValueError):
        cls.model_validate(dict(_VALID[cls], seq=2**63))  # construction has the same bound


@pytest.mark.parametrize("cls", m.MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_payload_size_is_capped(cls: type[m._Message]) -> None:
    doc = dict(_VALID[cls])
    padded = json.dumps(doc).encode()
    padded = padded[:-1] + b" " * (m.MAX_PAYLOAD_BYTES - len(padded)) + b"}"
    assert len(padded) == m.MAX_PAYLOAD_BYTES
    m.decode(cls, padded)  # whitespace up to the limit is still a valid message
    with pytest.raises(MessageError, match="over the limit"):
        m.decode(cls, padded + b" ")
    with pytest.raises(MessageError, match="over the limit"):
        m.decode(cls, bytearray(10 * 2**20))


@pytest.mark.parametrize("cls", m.MESSAGE_TYPES, ids=lambda c: c.__name__)
@pytest.mark.parametrize("depth", [1000, 30_000, 100_000])
def test_deep_nesting_is_a_message_error_not_recursion(cls: type[m._Message], depth: int) -> None:
    for doc in (b"[" * depth + b"]" * depth, b'{"a":' * depth + b"1" + b"}" * depth):
        with pytest.raises(MessageError):
            m.decode(cls, doc)
        inside = json.dumps(dict(_VALID[cls], drone="X")).encode()
        with pytest.raises(MessageError):
            m.decode(cls, inside.replace(b'"X"', doc))  # deep inside a valid message


def test_status_detail_length_is_bounded() -> None:
    doc = dict(_VALID[m.Status], detail="x" * m.MAX_DETAIL_CHARS)
    assert len(m.decode(m.Status, json.dumps(doc).encode()).detail) == m.MAX_DETAIL_CHARS
    doc["detail"] = "x" * (m.MAX_DETAIL_CHARS + 1)
    with pytest.raises(MessageError, match="detail"):
        m.decode(m.Status, json.dumps(doc).encode())


def test_huge_finite_floats_are_accepted_and_overflowing_ones_refused() -> None:
    # 1e308 is a finite float: bounds on positions are the station's (workspace), not the wire's;
    # 1e309 parses as infinity and is refused like any non-finite number.
    doc = dict(_VALID[m.State], yaw_rad=1e308)
    assert m.decode(m.State, json.dumps(doc).encode()).yaw_rad == 1e308
    with pytest.raises(MessageError, match="yaw_rad"):
        m.decode(m.State, json.dumps(doc).encode().replace(b"1e+308", b"1e309"))


# --- every key of a fleet, arbitrary payloads, through the bus --------------------------------

_KEYS = [
    *(f(FLEET_T, d) for f in (m.state_key, m.setpoint_key, m.status_key) for d in ("cf1", "cf2")),
    m.command_key(FLEET_T),
]
_EDGE_DOCS = st.builds(
    lambda cls, field, value: json.dumps(dict(_VALID[cls], **{field: value})).encode(),
    message_type,
    st.sampled_from(["seq", "stamp_ns", "drone", "pos_m", "thrust_mps2", "detail", "command"]),
    edge_int | edge_float | json_value,
)
_PAYLOADS = (
    st.binary(max_size=256)
    | json_value.map(lambda d: json.dumps(d).encode())
    | _EDGE_DOCS
    | st.sampled_from([b"[" * 100_000, b"{" * 70_000, b" " * (m.MAX_PAYLOAD_BYTES + 1)])
)


def test_message_type_of_key() -> None:
    assert m.message_type_of_key("swarm/t/cf1/state") is m.State
    assert m.message_type_of_key("swarm/t/cf1/setpoint") is m.Setpoint
    assert m.message_type_of_key("swarm/t/cf1/status") is m.Status
    assert m.message_type_of_key("swarm/t/@command") is m.Command
    for bad in ("swarm/t/@alive/sim", "swarm/t/cf1/other", "swarm/t/cf1", "x/t/cf1/state", ""):
        with pytest.raises(MessageError):
            m.message_type_of_key(bad)


@_PROPERTY
@given(sends=st.lists(st.tuples(st.sampled_from(_KEYS), _PAYLOADS), min_size=1, max_size=20))
def test_every_key_with_arbitrary_payloads_only_message_errors(
    sends: list[tuple[str, bytes]],
) -> None:
    outcomes: list[str] = []

    def receive(key: str, payload: bytes) -> None:
        try:
            msg = m.decode(m.message_type_of_key(key), payload)
        except MessageError:
            outcomes.append("dropped")
            return
        assert 0 <= msg.seq <= m.MAX_INT and 0 <= msg.stamp_ns <= m.MAX_INT
        outcomes.append("ok")

    with MemoryBus() as bus:
        bus.subscribe(f"swarm/{FLEET_T}/**", receive)
        bus.subscribe(m.command_key(FLEET_T), receive)
        for key, payload in sends:
            bus.publish(key, payload)
        assert bus.callback_errors == 0  # nothing but MessageError was ever raised
        n_over = sum(len(p) > m.MAX_PAYLOAD_BYTES for _, p in sends)
        assert len(outcomes) == len(sends) - n_over  # oversized ones never reach a callback
        assert sum(bus.oversized.values()) == n_over


# --- frames and batches -----------------------------------------------------------------------


def _frame(n: int = 3, **kw: object) -> m.StateFrame:
    rows = np.random.default_rng(n).normal(size=(n, 7))
    doc = {"seq": 1, "stamp_ns": 5, "worker": "sim", "drones": tuple(f"cf{i}" for i in range(n)),
           "data": m.pack_rows(rows), **kw}  # fmt: skip
    return m.StateFrame.model_validate(doc)


def test_frame_round_trip_is_exact() -> None:
    rows = np.random.default_rng(0).normal(size=(4, 7)) * 1e3
    f = m.StateFrame(seq=3, stamp_ns=7, worker="sim-a", drones=("a", "b", "c", "d"),
                     data=m.pack_rows(rows), sender="ab12")  # fmt: skip
    g = m.decode(m.StateFrame, m.encode(f))
    assert g == f
    np.testing.assert_array_equal(g.rows(), rows)  # float64 bytes: bit-exact, no tolerance
    b = m.SetpointBatch(seq=3, stamp_ns=7, worker="sim-a", drones=("a", "b"),
                        data=m.pack_rows(rows[:2]), modes="26")  # fmt: skip
    c = m.decode(m.SetpointBatch, m.encode(b))
    assert c.mode_names() == ["tracking", "stopped"]
    np.testing.assert_array_equal(c.rows(), rows[:2])


def test_a_frame_built_from_its_rows_is_the_frame_of_their_text() -> None:
    rows = np.random.default_rng(1).normal(size=(3, 7))
    kw = {"seq": 2, "stamp_ns": 9, "worker": "sim", "drones": ("a", "b", "c")}
    f = m.StateFrame.of_rows(rows, **kw)
    assert f == m.StateFrame(data=m.pack_rows(rows), **kw)
    assert m.encode(f) == m.encode(m.StateFrame(data=m.pack_rows(rows), **kw))
    rows[0, 0] = 1e9  # the message keeps its own copy
    assert f.rows()[0, 0] != 1e9
    g = m.decode(m.StateFrame, m.encode(f))
    for msg in (f, g):  # decoded once: the rows a message hands out are read-only
        with pytest.raises(ValueError, match="read-only"):
            msg.rows()[0, 0] = 0.0
    bad = rows.copy()
    bad[1, 3] = np.nan
    with pytest.raises(pydantic.ValidationError, match="NaN"):
        m.StateFrame.of_rows(bad, **kw)
    with pytest.raises(pydantic.ValidationError, match=r"rows of shape \(2, 7\) for 3 drones"):
        m.StateFrame.of_rows(rows[:2], **kw)
    with pytest.raises(pydantic.ValidationError, match="twice"):
        m.StateFrame.of_rows(rows, **{**kw, "drones": ("a", "a", "c")})
    b = m.SetpointBatch.of_rows(rows[:2], seq=1, stamp_ns=1, worker="w", drones=("a", "b"),
                                modes="23")  # fmt: skip
    assert m.decode(m.SetpointBatch, m.encode(b)) == b


def test_a_frame_encoder_writes_the_bytes_of_the_validated_frame() -> None:
    rng = np.random.default_rng(4)
    ids = tuple(f"d{i}" for i in range(m.MAX_FRAME_DRONES))
    fixed = {"sender": m.new_sender_id(), "worker": "sim-a", "drones": ids}
    enc = m.FrameEncoder(m.StateFrame, **fixed)
    for seq, stamp in ((0, 0), (1, 1_798_189_531_807_010_223), (m.MAX_INT, m.MAX_INT)):
        rows = rng.normal(size=(len(ids), 7)) * 10.0 ** rng.integers(-300, 300, (len(ids), 7))
        got = enc.encode(rows, seq=seq, stamp_ns=stamp)
        assert got == m.encode(m.StateFrame.of_rows(rows, seq=seq, stamp_ns=stamp, **fixed))
        back = m.decode(m.StateFrame, got)
        assert back.rows().tobytes() == rows.tobytes() and back.seq == seq
    bad = rows.copy()
    bad[7, 2] = np.inf
    with pytest.raises(ValueError, match="NaN or an infinity"):
        enc.encode(bad, seq=1, stamp_ns=1)
    with pytest.raises(ValueError, match="shape"):
        enc.encode(rows[:-1], seq=1, stamp_ns=1)
    with pytest.raises(ValueError, match="out of"):
        enc.encode(rows, seq=-1, stamp_ns=1)
    with pytest.raises(ValueError, match="no modes"):
        enc.encode(rows, seq=1, stamp_ns=1, modes=b"2" * len(ids))
    for seq in (True, 1.5, np.int64(3)):  # refused by the message's strict validation too
        with pytest.raises(ValueError, match="must be int"):
            enc.encode(rows, seq=seq, stamp_ns=1)  # type: ignore[arg-type]
        with pytest.raises(pydantic.ValidationError):
            m.StateFrame.of_rows(rows, seq=seq, stamp_ns=1, **fixed)
    with pytest.raises(pydantic.ValidationError):  # the fixed fields are validated, once
        m.FrameEncoder(m.StateFrame, **{**fixed, "drones": ("a", "a")})


def test_a_batch_encoder_writes_the_bytes_of_the_validated_batch() -> None:
    rng = np.random.default_rng(5)
    ids = tuple(f"cf{i}" for i in range(m.MAX_FRAME_DRONES))
    fixed = {"sender": m.new_sender_id(), "worker": "radio0", "drones": ids}
    enc = m.FrameEncoder(m.SetpointBatch, **fixed)
    for seq in (0, 7, m.MAX_INT):
        rows = rng.normal(size=(len(ids), 7)) * 10.0 ** rng.integers(-300, 300, (len(ids), 7))
        modes = "".join(rng.choice(list("0123456"), len(ids)))
        got = enc.encode(rows, seq=seq, stamp_ns=seq, modes=modes.encode("ascii"))
        want = m.SetpointBatch.of_rows(rows, seq=seq, stamp_ns=seq, modes=modes, **fixed)
        assert got == m.encode(want)
        assert m.decode(m.SetpointBatch, got).setpoints() == want.setpoints()
    for modes in ("2" * (len(ids) - 1), "7" + "2" * (len(ids) - 1), ""):  # refused by both
        with pytest.raises(ValueError, match="ASCII digits"):
            enc.encode(rows, seq=1, stamp_ns=1, modes=modes.encode("ascii"))
        with pytest.raises(pydantic.ValidationError):
            m.SetpointBatch.of_rows(rows, seq=1, stamp_ns=1, modes=modes, **fixed)
    with pytest.raises(ValueError, match="ASCII digits"):  # bytes only: no str to encode
        enc.encode(rows, seq=1, stamp_ns=1, modes="2" * len(ids))  # type: ignore[arg-type]
    with pytest.raises(pydantic.ValidationError):
        m.FrameEncoder(m.SetpointBatch, **{**fixed, "worker": "bad worker"})


def test_a_frames_rows_follow_its_text_through_copies() -> None:
    rows = np.random.default_rng(2).normal(size=(3, 7))
    kw = {"seq": 2, "stamp_ns": 9, "worker": "sim", "drones": ("a", "b", "c")}
    f = m.StateFrame.of_rows(rows, **kw)
    assert f.rows().tobytes() == rows.tobytes()  # bit for bit
    other = np.random.default_rng(3).normal(size=(3, 7))
    g = f.model_copy(update={"data": m.pack_rows(other)})  # frozen: "edited" by a copy
    assert g.rows().tobytes() == other.tobytes()
    for h in (pickle.loads(pickle.dumps(f)), copy.deepcopy(f)):
        assert h == f and h.rows().tobytes() == rows.tobytes()
        assert not h.rows().flags.writeable
    # a caller's own validation context cannot pass rows off as the text's
    doc = {**kw, "data": m.pack_rows(rows)}
    fake = m.StateFrame.model_validate(doc, context={"rows": np.zeros((3, 7))})
    assert fake.rows().tobytes() == rows.tobytes()


def test_largest_frame_fits_the_payload_limit() -> None:
    n = m.MAX_FRAME_DRONES
    ids = tuple(f"drone-{i:058d}" for i in range(n))  # 64-character names: the worst case
    rows = np.full((n, 7), -1.2345678901234567e-300)
    f = m.StateFrame(seq=m.MAX_INT, stamp_ns=m.MAX_INT, worker="w" * 64, drones=ids,
                     data=m.pack_rows(rows), sender="f" * 32)  # fmt: skip
    sp = m.SetpointBatch(seq=m.MAX_INT, stamp_ns=m.MAX_INT, worker="w" * 64, drones=ids,
                         data=m.pack_rows(rows), modes="6" * n, sender="f" * 32)  # fmt: skip
    for msg in (f, sp):
        payload = m.encode(msg)
        assert len(payload) <= m.MAX_PAYLOAD_BYTES
        assert m.decode(type(msg), payload) == msg
    with pytest.raises(MessageError, match="drones"):
        m.decode(m.StateFrame, json.dumps(
            dict(json.loads(m.encode(f)), drones=[*ids, "one-more"])).encode())  # fmt: skip


@pytest.mark.parametrize(
    "change, match",
    [
        ({"data": m.pack_rows(np.ones((2, 7)))}, "rows of 7"),  # 2 rows for 3 drones
        ({"data": m.pack_rows(np.ones((3, 6)))}, "rows of 7"),
        ({"data": m.pack_rows(np.full((3, 7), np.nan))}, "NaN or an infinity"),
        ({"data": m.pack_rows(np.full((3, 7), np.inf))}, "NaN or an infinity"),
        ({"data": "!" * len(m.pack_rows(np.ones((3, 7))))}, "not base64"),
        ({"data": 12}, "data"),
        ({"drones": ["cf0", "cf0", "cf1"]}, "twice"),
        ({"drones": []}, "drones"),
        ({"drones": ["cf0", "cf/1", "cf2"]}, "drones"),
        ({"worker": "a/b"}, "worker"),
        ({"modes": "222"}, "modes"),  # a State frame has no modes
    ],
)
def test_malformed_frames_are_refused(change: dict[str, object], match: str) -> None:
    doc = dict(json.loads(m.encode(_frame())), **change)
    with pytest.raises(MessageError, match=match):
        m.decode(m.StateFrame, json.dumps(doc).encode())


@pytest.mark.parametrize(
    "change, match",
    [
        ({"modes": "2"}, "modes"),
        ({"modes": "27"}, "modes"),
        ({"modes": "x"}, "modes"),
        ({}, "modes"),
    ],  # fmt: skip
)
def test_malformed_batches_are_refused(change: dict[str, object], match: str) -> None:
    doc = {"v": 1, "seq": 0, "stamp_ns": 0, "worker": "sim", "drones": ["a", "b"],
           "data": m.pack_rows(np.zeros((2, 7))), **change}  # fmt: skip
    with pytest.raises(MessageError, match=match):
        m.decode(m.SetpointBatch, json.dumps(doc).encode())


def test_worker_keys() -> None:
    assert m.worker_states_key("f", "sim") == "swarm/f/@worker/sim/states"
    assert m.worker_setpoints_key("f", "sim-a") == "swarm/f/@worker/sim-a/setpoints"
    assert m.worker_of_key("swarm/f/@worker/sim-a/states") == "sim-a"
    assert m.message_type_of_key("swarm/f/@worker/sim/states") is m.StateFrame
    assert m.message_type_of_key("swarm/f/@worker/sim/setpoints") is m.SetpointBatch
    for bad in ("swarm/f/sim/states", "swarm/f/@worker/a/b/states", "swarm/f/@worker/sim/x"):
        with pytest.raises(MessageError):
            m.message_type_of_key(bad)
    with pytest.raises(MessageError):
        m.worker_of_key("swarm/f/cf1/state")
    with pytest.raises(ValueError):
        m.worker_states_key("f", "a/b")
    # a frame key never matches the per-drone subscriptions, nor a worker's liveliness
    bus = MemoryBus()
    got: list[str] = []
    bus.subscribe(m.state_key("f", "*"), lambda k, p: got.append(k))
    bus.subscribe("swarm/f/**", lambda k, p: got.append(k))
    bus.publish(m.worker_states_key("f", "sim"), m.encode(_frame()))
    assert got == []
