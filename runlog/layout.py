"""The Foxglove layout of a hybrid test, built with ``foxglove-sdk``'s layout types (``foxglove.layouts``).

One layout opens a live run (``--live``, :mod:`runlog.live`) and a recorded
MCAP log alike: both carry ``/hybrid/tick`` with the same field names and
shapes (a scalar for a size-1 field, an array otherwise) and ``/events``;
the 3D panel draws ``/rig/scene``, which the live view publishes.

Panels: the gap; y_vir against y_exp; mu and nu; P_in with the violation
flag (1 while P_in < P_lim, the run's ``supervisor.p_lim``, or the energy
test fails) on the right axis; E_in and the energy-aware observer E_obs;
the 3D rig; the events. The shipped layout
(``docs/foxglove/rtht-rig.json``) is :func:`layout` for one interface DOF;
``python -m runlog.layout --n-iface N -o FILE`` writes it for N.

:func:`message_paths` lists every message path the layout reads, so a test
checks each against a log's own schema.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import re
import sys

__all__ = ["layout", "layout_json", "message_paths", "SHIPPED"]

#: the layout the repository ships (one interface DOF: the paper's cases)
SHIPPED = pathlib.Path(__file__).resolve().parents[1] / "docs" / "foxglove" / "rtht-rig.json"


def _field(name: str, n_iface: int, i: int = 0) -> str:
    return f"/hybrid/tick.{name}" if n_iface == 1 else f"/hybrid/tick.{name}[{i}]"


def layout(n_iface: int = 1):
    """The layout (a ``foxglove.layouts.Layout``) for ``n_iface`` interface DOF."""
    import foxglove.layouts as fl

    def series(name, label, color=None, i=0, style=None):
        return fl.PlotSeries(value=_field(name, n_iface, i) if name not in _SCALARS else f"/hybrid/tick.{name}",
                             label=label, color=color, line_style=style, timestamp_method="receiveTime")

    def plot(title, paths, y_label):
        return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=paths, show_legend=True, legend_display="top",
                                                             y_axis_label=y_label, time_window_mode="automatic"))

    dofs = range(n_iface)
    gap = plot("gap = y_vir - y_exp [m]", [series("gap", f"gap[{i}]", i=i) for i in dofs], "m")
    y = plot("y_vir and y_exp [m]", [s for i in dofs for s in (series("y_vir", f"y_vir[{i}]", "#1f77b4", i),
                                                               series("y_exp", f"y_exp[{i}]", "#d62728", i))], "m")
    mu = plot("mu [1/s] and nu [-]", [series("mu", "mu"), fl.PlotSeries(
        value="/hybrid/tick.nu", label="nu", use_right_y_axis=True, timestamp_method="receiveTime")], "1/s")
    power = plot("P_in [W]; violation: P_in < P_lim (right)", [series("power_in", "P_in = lambda . g'"),
                                            fl.PlotSeries(value="/hybrid/tick.violation", label="violation (right)",
                                                          use_right_y_axis=True, line_interpolation="step",
                                                          timestamp_method="receiveTime")], "W")
    energy = plot("E_in and E_obs [J]", [series("energy_in", "E_in"), series("energy_obs", "E_obs (leaky)",
                                                                              style="dashed")], "J")
    three = fl.ThreeDeePanel(title="the rig (live: /rig/scene)", config=fl.ThreeDeeConfig(
        topics={"/rig/scene": fl.BaseRendererSceneUpdateTopicSettings(visible=True)},
        camera_state=fl.ThreeDeeCameraState(distance=0.6, perspective=True, phi=60.0, target=(0.0, 0.0, 0.0),
                                            theta_offset=45.0)))
    events = fl.RawMessagesPanel(title="events", config=fl.RawMessagesConfig(topic_path="/events", expansion="all"))
    left = fl.SplitContainer(direction="column", items=[fl.SplitItem(content=gap), fl.SplitItem(content=y),
                                                        fl.SplitItem(content=mu)])
    mid = fl.SplitContainer(direction="column", items=[fl.SplitItem(content=power), fl.SplitItem(content=energy),
                                                       fl.SplitItem(content=events)])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=2, content=left), fl.SplitItem(proportion=2, content=mid),
        fl.SplitItem(proportion=1.5, content=three)]))


_SCALARS = {"t", "phase", "power_in", "energy_in", "energy_obs", "mu", "mu_bar", "gamma", "nu", "a_mu", "a_gamma",
            "violation", "reidentify", "status", "lateness", "compute_time"}


def layout_json(n_iface: int = 1) -> str:
    """The layout as the JSON text Foxglove imports (indented, stable)."""
    return json.dumps(json.loads(layout(n_iface).to_json()), indent=1, sort_keys=True) + "\n"


def message_paths(text: str) -> list[tuple[str, str]]:
    """``(topic, field path)`` of every message path in a layout's JSON (``/topic.field[i]``)."""
    out = []
    for m in re.finditer(r'"(?:value|topicPath)":\s*"(/[^"]+)"', text):
        p = m.group(1)
        topic, _, rest = p.partition(".") if not p.startswith("/hybrid/tick") else ("/hybrid/tick", "", p[13:])
        if p.startswith("/hybrid/tick"):
            rest = p[len("/hybrid/tick."):]
        out.append((topic, rest))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Write the Foxglove layout of a hybrid test.")
    ap.add_argument("--n-iface", type=int, default=1, help="interface DOF of the runs it shows")
    ap.add_argument("-o", "--out", default="-", help="file (default: stdout)")
    a = ap.parse_args(argv)
    if a.n_iface < 1:
        print("error: --n-iface must be >= 1", file=sys.stderr)
        return 2
    text = layout_json(a.n_iface)
    if a.out == "-":
        sys.stdout.write(text)
    else:
        pathlib.Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(a.out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
