"""The Foxglove layout of the live view (``lfh_casadi/data/foxglove-layout.json``).

Built with ``foxglove-sdk``'s layout types (:mod:`foxglove.layouts`), so the
shipped file is what :func:`layout_json` returns (a test checks it)::

    python -m bridge.nodes.foxglove_layout > lfh_casadi/data/foxglove-layout.json

Panels: the 3D scene (drone, arrows, constraint rows, obstacles; world frame,
following the drone), the FPV camera (``/lfh/image/rgb``, the MuJoCo rig's),
the force magnitude and its components, the edit being replayed by ``lfh
annotate --replay`` (the editor's scale and the recorded and played force
magnitudes), and each node's watchdog state.
"""

from __future__ import annotations

import json
import sys

from bridge.nodes.foxglove_scene import (
    IMAGE_TOPIC_PREFIX,
    TOPIC_CONSTRAINTS,
    TOPIC_DRONE,
    TOPIC_FORCE,
    TOPIC_OBSTACLES,
    TOPIC_REPLAY,
    TOPIC_WATCHDOG,
    foxglove_module,
)

#: camera shown in the image panel
FPV_CAMERA = "rgb"
#: nodes whose watchdog state is plotted
WATCHDOG_NODES = ("haptic", "sim", "stylus")


def layout() -> object:
    """Return the live view's ``foxglove.layouts.Layout``."""
    foxglove_module()
    import foxglove.layouts as fl

    scene = {t: fl.BaseRendererSceneUpdateTopicSettings(visible=True)
             for t in (TOPIC_DRONE, TOPIC_CONSTRAINTS, TOPIC_OBSTACLES)}
    three_d = fl.ThreeDeePanel(
        title="scene (world)",
        config=fl.ThreeDeeConfig(
            follow_tf="base_link", fixed_frame="world", follow_mode="follow-position",
            camera_state=fl.ThreeDeeCameraState(distance=14.0, perspective=True, phi=50.0),
            topics=scene,
            layers={"grid": fl.BaseRendererGridLayerSettings()}))
    image = fl.ImagePanel(title="FPV", config=fl.ImageConfig(
        image_mode=fl.ImageModeConfig(image_topic=IMAGE_TOPIC_PREFIX + FPV_CAMERA)))
    force = fl.PlotPanel(title="haptic force [N]", config=fl.PlotConfig(paths=[
        fl.PlotSeries(value=f"{TOPIC_FORCE}.norm_n", label="|F|"),
        fl.PlotSeries(value=f"{TOPIC_FORCE}.force_n.x", label="F x"),
        fl.PlotSeries(value=f"{TOPIC_FORCE}.force_n.y", label="F y"),
        fl.PlotSeries(value=f"{TOPIC_FORCE}.force_n.z", label="F z"),
    ]))
    replay = fl.PlotPanel(title="replayed edit (lfh annotate --replay)", config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=f"{TOPIC_REPLAY}.rho_hat", label="rho_hat"),
               fl.PlotSeries(value=f"{TOPIC_REPLAY}.norm0_n", label="|F0| [N]"),
               fl.PlotSeries(value=f"{TOPIC_REPLAY}.norm_n", label="|rho_hat F0| [N]")]))
    watchdog = fl.PlotPanel(title="watchdog (0 ok, 1 warn, 2 tripped)", config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=f"{TOPIC_WATCHDOG}.worst", label="worst",
                             line_interpolation="step")]
        + [fl.PlotSeries(value=f"{TOPIC_WATCHDOG}.nodes.{n}.watchdog", label=n,
                         line_interpolation="step") for n in WATCHDOG_NODES]))
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=2, content=image),
        fl.SplitItem(proportion=2, content=force),
        fl.SplitItem(proportion=1, content=replay),
        fl.SplitItem(proportion=1, content=watchdog),
    ])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=three_d),
        fl.SplitItem(proportion=2, content=right),
    ]))


def layout_json() -> str:
    """Return the layout as the JSON text of the shipped file (indented, newline-terminated)."""
    return json.dumps(json.loads(layout().to_json()), indent=2) + "\n"


if __name__ == "__main__":
    sys.stdout.write(layout_json())
