"""Render an MJCF scene to PNG, headless (``rig render MODEL -o FILE``).

Uses MuJoCo's offscreen renderer; on a machine without a display set
``MUJOCO_GL=egl`` (the default chosen here when no display is present).
"""
from __future__ import annotations

import os
import pathlib

__all__ = ["render_scene", "register", "run"]


def render_scene(model: str, path: str | pathlib.Path, width: int = 960, height: int = 540,
                 azimuth: float = 135.0, elevation: float = -25.0, distance: float | None = None) -> pathlib.Path:
    """Render assembly ``model`` (models_mjcf name or MJCF path) at rest to a PNG file."""
    if "DISPLAY" not in os.environ:
        os.environ.setdefault("MUJOCO_GL", "egl")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.image
    import mujoco

    from models_mjcf import model_path
    m = mujoco.MjModel.from_xml_path(str(model_path(model)))
    m.vis.global_.offwidth = max(m.vis.global_.offwidth, width)
    m.vis.global_.offheight = max(m.vis.global_.offheight, height)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    cam = mujoco.MjvCamera()
    mujoco.mjv_defaultFreeCamera(m, cam)
    cam.azimuth, cam.elevation = azimuth, elevation
    if distance is not None:
        cam.distance = distance
    with mujoco.Renderer(m, height, width) as r:
        r.update_scene(d, camera=cam)
        img = r.render()
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    matplotlib.image.imsave(path, img)
    return path


def register(subparsers) -> None:
    p = subparsers.add_parser("render", help="render an MJCF scene to PNG (headless)")
    p.add_argument("model", help="models_mjcf assembly name or MJCF path")
    p.add_argument("-o", "--output", default="scene.png")
    p.add_argument("--width", type=int, default=960)
    p.add_argument("--height", type=int, default=540)
    p.add_argument("--azimuth", type=float, default=135.0)
    p.add_argument("--elevation", type=float, default=-25.0)
    p.add_argument("--distance", type=float, default=None)
    p.set_defaults(func=run)


def run(args) -> int:
    try:
        out = render_scene(args.model, args.output, args.width, args.height, args.azimuth,
                           args.elevation, args.distance)
    except (ValueError, OSError, RuntimeError) as e:
        print(f"error: {e}")
        return 2
    print(f"wrote {out}")
    return 0
