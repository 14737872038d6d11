"""Wire message decode speed: 1000 State messages, best of 5 (prints one JSON object)."""

import json
import time

from station import messages as m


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
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        for p in payloads:
            m.decode(m.State, p)
        best = min(best, time.perf_counter() - t0)
    print(json.dumps({"decode_1000_state_ms": best * 1e3, "us_per_message": best * 1e3}))


if __name__ == "__main__":
    main()
