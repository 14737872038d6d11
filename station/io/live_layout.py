"""The Foxglove layout of the live view (``configs/foxglove-layout.json``), built with the SDK.

    python -m station.io.live_layout configs/fleet.yaml > configs/foxglove-layout.json

Built with ``foxglove.layouts`` (the SDK's typed layout model, so the JSON is in the form
the SDK writes for the app): a 3-D panel on ``/scene`` and the poses, in frame "world"; a
plot of each drone's tracking error (``/<drone>/tracking.err_m``); a plot of each drone's use
of its input limits (``thrust_use``, ``roll_use``, ``pitch_use``: 1.0 is the limit, drawn as
the top of the axis); the fleet's mode table (``/live/fleet.drones``); the modes over time
(state transitions of ``/<drone>/setpoint.mode``). It works for a recorded log opened in
Foxglove too, except the live-only topics (``/scene``, ``/<drone>/tracking``, ``/live/...``).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from station.io.live import FLEET_TOPIC, SCENE_TOPIC, TRACKING_LEAF


def foxglove_layout(drone_ids: Sequence[str]) -> str:
    """The layout JSON for a fleet of these drones."""
    import foxglove.layouts as fl

    three_d = fl.ThreeDeePanel(
        title="fleet (3-D)",
        config=fl.ThreeDeeConfig(
            follow_tf="world",
            topics={
                SCENE_TOPIC: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                **{f"/{d}/pose": fl.BaseRendererPoseTopicSettings(visible=False)
                   for d in drone_ids},
            },
        ),
    )  # fmt: skip
    error = fl.PlotPanel(
        title="tracking error (m)",
        config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=f"/{d}/{TRACKING_LEAF}.err_m", label=f"{d} error")
                   for d in drone_ids],
            min_y_value=0.0, y_axis_label="m", show_legend=True,
        ),
    )  # fmt: skip
    inputs = fl.PlotPanel(
        title="inputs / limits (1 = the limit)",
        config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=f"/{d}/{TRACKING_LEAF}.{q}_use", label=f"{d} {q}")
                   for d in drone_ids for q in ("thrust", "roll", "pitch")],
            min_y_value=0.0, max_y_value=1.05, y_axis_label="use of the limit",
            show_legend=True,
        ),
    )  # fmt: skip
    table = fl.TablePanel(title="modes", config=fl.TableConfig(topic_path=f"{FLEET_TOPIC}.drones"))
    modes = fl.StateTransitionsPanel(
        title="modes over time",
        config=fl.StateTransitionsConfig(
            paths=[fl.StateTransitionsSeries(value=f"/{d}/setpoint.mode", label=d)
                   for d in drone_ids],
        ),
    )  # fmt: skip
    layout = fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[
                fl.SplitItem(proportion=3, content=three_d),
                fl.SplitItem(proportion=2, content=fl.SplitContainer(
                    direction="column",
                    items=[fl.SplitItem(content=error), fl.SplitItem(content=inputs),
                           fl.SplitItem(content=table), fl.SplitItem(content=modes)],
                )),
            ],
        ),
    )  # fmt: skip
    return layout.to_json()


def main(argv: Sequence[str] | None = None) -> int:
    import json

    from station.config import load_fleet

    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 1:
        print("usage: python -m station.io.live_layout FLEET.yaml > layout.json", file=sys.stderr)
        return 2
    fleet = load_fleet(args[0])
    print(json.dumps(json.loads(foxglove_layout(fleet.drone_ids)), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
