"""Wire message encode/decode speed, best of 5 (prints one JSON object).

- 1000 per-drone ``State`` messages decoded;
- one ``StateFrame`` of ``MAX_FRAME_DRONES`` drones encoded and decoded (rows unpacked), per
  drone; and the same numbers as a JSON list of floats (what a frame without ``pack_rows``
  would carry), parsed and checked by the same strict pydantic settings.
"""

import json
import time

import numpy as np
from pydantic import BaseModel, ConfigDict

from station import messages as m


def best(fn, repeat: int = 5) -> float:
    out = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out = min(out, time.perf_counter() - t0)
    return out


class _ListFrame(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)
    drones: tuple[str, ...]
    rows: tuple[tuple[float, float, float, float, float, float, float], ...]


def main():
    payloads = [
        m.encode(
            m.State(
                drone="cf1",
                seq=i,
                stamp_ns=i,
                pos_m=(0.001 * i, 1.0, 2.0),
                vel_mps=(0.0, 0.0, 0.0),
                yaw_rad=0.0,
            )
        )  # fmt: skip
        for i in range(1000)
    ]
    t_state = best(lambda: [m.decode(m.State, p) for p in payloads])

    n = m.MAX_FRAME_DRONES
    ids = tuple(f"cf{i}" for i in range(n))
    rows = np.random.default_rng(0).normal(size=(n, 7))

    def make() -> bytes:
        return m.encode(m.StateFrame(seq=1, stamp_ns=1, sender="ab", worker="sim", drones=ids,
                                     data=m.pack_rows(rows)))  # fmt: skip

    frame = make()
    t_enc = best(lambda: [make() for _ in range(20)]) / 20
    t_dec = best(lambda: [m.decode(m.StateFrame, frame).rows() for _ in range(20)]) / 20
    as_list = json.dumps({"drones": ids, "rows": rows.tolist()}).encode()
    t_list = best(lambda: [np.array(_ListFrame.model_validate_json(as_list).rows)
                           for _ in range(20)]) / 20  # fmt: skip
    print(json.dumps({
        "decode_1000_state_ms": t_state * 1e3,
        "us_per_state": t_state * 1e3,
        "frame_drones": n,
        "frame_bytes": len(frame),
        "frame_encode_us_per_drone": t_enc * 1e6 / n,
        "frame_decode_us_per_drone": t_dec * 1e6 / n,
        "json_list_bytes": len(as_list),
        "json_list_decode_us_per_drone": t_list * 1e6 / n,
    }))  # fmt: skip


if __name__ == "__main__":
    main()
