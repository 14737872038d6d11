"""The live view as a user opens it: ``station up --live`` and ``station replay LOG --live``
served through the Foxglove SDK, read by a real WebSocket client speaking ``foxglove.sdk.v1``.

Real processes and sockets on 127.0.0.1 (free ports), waits on events with timeouts, every
process stopped by PID.
"""

from __future__ import annotations

import json
import re
import signal
import sys
from pathlib import Path

import numpy as np
import pytest
from foxglove_client import FoxgloveClient
from test_integration import DRONES, Proc, Run, free_port

from station.config import SEPARATION_RADII_M

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "io"))
from test_live_sink import entities, spheres  # noqa: E402  (a SceneUpdate as the viewer got it)

pytestmark = pytest.mark.integration

LOG_TOPICS = {
    f"/{d}/{leaf}"
    for d in DRONES
    for leaf in ("state", "pose", "reference", "setpoint", "mode", "input", "status")
}
LOG_TOPICS |= {"/station/tick", "/station/command"}  # fmt: skip


@pytest.fixture(scope="module")
def law_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("law-cache-live")


@pytest.fixture
def run(tmp_path, law_cache):
    r = Run(tmp_path, law_cache)
    yield r
    r.cleanup()


def rate_hz(times: list[float]) -> float:
    """Messages per second over the span of ``times`` (s)."""
    return (len(times) - 1) / (times[-1] - times[0])


def ticks(client: FoxgloveClient, t0: float, t1: float) -> list[dict]:
    return [json.loads(p) for t, _, _, p in client.received(["/station/tick"]) if t0 <= t < t1]


def test_station_up_live_and_replay_live_serve_the_same_channels(run, tmp_path):
    live_port = free_port()
    st = run.start("--live", f"127.0.0.1:{live_port}")
    _, m = st.wait_line(r"live view on (ws://\S+)", 30.0)
    url = m.group(1)
    assert url == f"ws://127.0.0.1:{live_port}"
    viewer = FoxgloveClient(url)
    stuck = None
    try:
        viewer.wait(lambda: LOG_TOPICS | {"/scene"} <= set(viewer.topics()), 20.0, "channels")
        topics = viewer.topics()
        # the log's schemas, by name and encoding; the scene as the SDK's typed SceneUpdate
        assert topics["/cf1/pose"]["schemaName"] == "foxglove.PoseInFrame"
        assert topics["/cf1/state"]["schemaName"] == "State"
        assert topics["/station/tick"]["schemaName"] == "Tick"
        assert all(topics[t]["encoding"] == "json" for t in LOG_TOPICS)
        assert topics["/scene"]["schemaName"] == "foxglove.SceneUpdate"
        assert {f"/{d}/tracking" for d in DRONES} <= set(topics)

        # phase 1: one healthy viewer, 2 s of flight
        st.wait_line(r"all 4 drones reported", 60.0)
        viewer.wait(lambda: len(viewer.received(["/station/tick"])) >= 5, 20.0, "ticks")
        t_a = viewer.received(["/station/tick"])[-1][0]
        viewer.wait(lambda: viewer.received()[-1][0] > t_a + 2.0, 10.0, "2 s of flight")
        # phase 2: a second viewer subscribes to everything and never reads again
        stuck = FoxgloveClient(url, stall=True)
        stuck.wait(lambda: bool(stuck.subscribed), 10.0, "the stuck viewer's subscription")
        t_b = viewer.received()[-1][0]
        viewer.wait(lambda: viewer.received()[-1][0] > t_b + 3.0, 10.0, "3 s more")
        t_c = viewer.received()[-1][0]

        for d in DRONES:  # poses at the tick rate (10 Hz: the newest state of each tick)
            times = [t for t, *_ in viewer.received([f"/{d}/pose"]) if t_a <= t < t_c]
            assert 8.0 <= rate_hz(times) <= 12.0, (d, rate_hz(times))
            pose = json.loads(viewer.received([f"/{d}/pose"])[-1][3])
            assert pose["frame_id"] == "world" and pose["pose"]["position"]["z"] > 0.1
        scenes = [t for t, *_ in viewer.received(["/scene"]) if t_a <= t < t_c]
        assert 8.0 <= rate_hz(scenes) <= 12.0
        tracking = json.loads(viewer.received(["/cf1/tracking"])[-1][3])
        assert tracking["err_m"] < 0.2 and 0.0 < tracking["thrust_use"] < 1.0
        # each drone inside its separation ellipsoid (the fleet's default radii), translucent
        scene = entities(viewer.received(["/scene"])[-1][3])
        for d in DRONES:
            body, ellipsoid, _reference = spheres(scene[f"drone/{d}"])
            assert ellipsoid[0] == pytest.approx(body[0])
            assert ellipsoid[1] == pytest.approx(tuple(2 * r for r in SEPARATION_RADII_M))
            assert 0.0 < ellipsoid[2][3] < 1.0

        # the stuck viewer changes nothing in the station's tick timing
        before, after = ticks(viewer, t_a, t_b), ticks(viewer, t_b, t_c)
        assert len(after) >= 25, len(after)
        period_ms = np.diff([k["stamp_ns"] for k in after]) / 1e6
        assert np.median(period_ms) == pytest.approx(100.0, abs=5.0), period_ms
        assert period_ms.max() < 250.0, period_ms
        assert after[-1]["overruns_total"] == before[-1]["overruns_total"]
        work_before = np.median([k["compute_ms"] for k in before])
        work_after = np.median([k["compute_ms"] for k in after])
        assert work_after < 2.0 * work_before + 2.0, (work_before, work_after)
        code = st.wait(90.0)
        assert code == 0, st.text
    finally:
        viewer.close()
        if stuck is not None:
            stuck.close()
    log = Path(re.search(r"log (\S+\.mcap)", st.text).group(1))

    # --- the recorded run, served the same way with its timing --------------------------------
    replay_port = free_port()
    argv = [sys.executable, "-m", "station.cli.main", "replay", str(log), "--live",
            f"127.0.0.1:{replay_port}"]  # fmt: skip
    rp = Proc(argv, run.env)
    again = None
    try:
        _, m = rp.wait_line(r"live view on (ws://\S+)", 60.0)
        again = FoxgloveClient(m.group(1))
        again.wait(lambda: LOG_TOPICS | {"/scene"} <= set(again.topics()), 20.0, "channels")
        assert {t: again.topics()[t]["schemaName"] for t in LOG_TOPICS} == {
            t: topics[t]["schemaName"] for t in LOG_TOPICS
        }
        again.wait(lambda: len(again.received(["/cf1/pose"])) >= 30, 30.0, "replayed poses")
        for d in DRONES:  # recorded at 10 Hz, replayed at rate 1: 10 Hz
            times = [t for t, *_ in again.received([f"/{d}/pose"])][-25:]
            # the median gap, not the mean rate: a replay that fell behind on a busy machine
            # catches up in a burst (CI once saw 12.03 Hz over these 24 gaps)
            gap_s = float(np.median(np.diff(times)))
            assert 0.08 <= gap_s <= 0.125, (d, gap_s, rate_hz(times))
        assert again.received(["/scene"])
        rp.proc.send_signal(signal.SIGINT)
        assert rp.wait(30.0) == 0, rp.text
        assert re.search(r"live\s+\d+ messages on \d+ topics served", rp.text), rp.text
    finally:
        if again is not None:
            again.close()
        if rp.proc.poll() is None:
            rp.proc.kill()
            rp.wait(10.0)
