"""Render an MJCF scene to PNG, or a logged run to a film, headless.

* ``rig render MODEL -o scene.png``: the assembly at rest.
* ``rig render --log LOG.mcap -o run.gif`` (or ``.mp4``): the run replayed
  through the MJCF attached to its log (the log is self-contained): the
  measured interface position ``y_exp`` drives the stroke joint, frame by
  frame, with a strip below showing the gap and mu up to that moment.
  ``--speed`` is rig seconds per film second, ``--fps`` the film's rate,
  ``--t0/--t1`` a window of rig time. GIF needs nothing more (Pillow comes
  with matplotlib); MP4 needs ``ffmpeg`` on the PATH (Debian: ``apt install
  ffmpeg``), and says so in one line when it is not there.

MuJoCo's offscreen renderer needs an OpenGL context; without a display
``MUJOCO_GL=egl`` is chosen (``osmesa`` also works where EGL is missing:
set ``MUJOCO_GL=osmesa``).
"""
from __future__ import annotations

import math
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile

__all__ = ["render_scene", "render_log", "register", "run"]


def _gl() -> None:
    if "DISPLAY" not in os.environ:
        os.environ.setdefault("MUJOCO_GL", "egl")


def render_scene(model: str, path: str | pathlib.Path, width: int = 960, height: int = 540,
                 azimuth: float = 135.0, elevation: float = -25.0, distance: float | None = None) -> pathlib.Path:
    """Render assembly ``model`` (models_mjcf name or MJCF path) at rest to a PNG file."""
    _gl()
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


def _strip(width: int, height: int, t, gap, mu, t_now: float, t0: float, t1: float, gap_max: float, mu_max: float):
    """The strip under a frame: gap (and mu, scaled) over [t0, t_now], axes to t1, values printed."""
    import numpy as np
    from PIL import Image, ImageDraw
    img = Image.new("RGB", (width, height), (250, 250, 250))
    dr = ImageDraw.Draw(img)
    pad = 6
    w, h = width - 2 * pad, height - 22
    k = int(np.searchsorted(t, t_now, side="right"))
    sl = slice(max(0, int(np.searchsorted(t, t0))), k)
    tt, gg, mm = t[sl], gap[sl], mu[sl]
    if len(tt) > 1:
        step = max(1, len(tt) // (2 * w))
        x = pad + (tt[::step] - t0) / max(t1 - t0, 1e-12) * w
        yg = 18 + h / 2 - np.clip(gg[::step] / gap_max, -1, 1) * (h / 2 - 2)
        ym = 18 + h - np.clip(mm[::step] / mu_max, 0, 1) * (h - 2)
        dr.line(list(zip(x.tolist(), ym.tolist())), fill=(255, 127, 14), width=1)
        dr.line(list(zip(x.tolist(), yg.tolist())), fill=(31, 119, 180), width=1)
    dr.line([(pad, 18 + h / 2), (pad + w, 18 + h / 2)], fill=(180, 180, 180))
    g_now = gap[k - 1] if k else float("nan")
    m_now = mu[k - 1] if k else float("nan")
    dr.text((pad, 2), f"t = {t_now:7.3f} s   gap = {1e3 * g_now:+8.3f} mm (blue, +/-{1e3 * gap_max:.3g} mm)   "
                      f"mu = {m_now:.4g} 1/s (orange, 0..{mu_max:.4g})", fill=(20, 20, 20))
    return img


def render_log(log_path: str | pathlib.Path, out: str | pathlib.Path, *, fps: float = 15.0, speed: float = 1.0,
               t0: float | None = None, t1: float | None = None, width: int = 640, height: int = 360,
               strip_height: int = 110, joint: str | None = None) -> dict:
    """Replay a run log through its own MJCF into a GIF or MP4 film; returns what was written.

    Raises
    ------
    ValueError
        One line: the log lacks its MJCF or its ticks, the window is empty, the suffix is not .gif/.mp4,
        or ffmpeg is missing for .mp4.
    """
    import numpy as np
    out = pathlib.Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ValueError(f"-o {out}: the film must be .gif or .mp4")
    if suffix == ".mp4" and shutil.which("ffmpeg") is None:
        raise ValueError("-o *.mp4 needs ffmpeg on the PATH (Debian: apt install ffmpeg); or write a .gif")
    if not (fps > 0 and speed > 0):
        raise ValueError(f"--fps and --speed must be > 0, got {fps} and {speed}")
    from runlog import read_attachments, read_ticks
    log_path = pathlib.Path(log_path)
    if not log_path.is_file():
        raise ValueError(f"{log_path}: no such file")
    att = read_attachments(log_path)
    mjcf = {k[len("mjcf/"):]: v for k, v in att.items() if k.startswith("mjcf/")}
    if not mjcf:
        raise ValueError(f"{log_path}: the log carries no MJCF attachment (mjcf/...): nothing to render")
    ticks = read_ticks(log_path)
    if "t" not in ticks or not len(ticks["t"]):
        raise ValueError(f"{log_path}: the log has no ticks")
    t = np.asarray(ticks["t"], dtype=float)
    y = np.asarray(ticks["y_exp"], dtype=float).reshape(len(t), -1)[:, 0]
    gap = np.asarray(ticks["gap"], dtype=float).reshape(len(t), -1)[:, 0]
    mu = np.asarray(ticks["mu"], dtype=float)
    lo = t[0] if t0 is None else float(t0)
    hi = t[-1] if t1 is None else float(t1)
    if not hi > lo:
        raise ValueError(f"--t0/--t1: the window [{lo}, {hi}] s of the log [{t[0]}, {t[-1]}] s is empty")
    if joint is None and "config.toml" in att:
        import tomllib
        try:
            joint = tomllib.loads(att["config.toml"].decode()).get("rig", {}).get("drive_params", {}).get("joint")
        except (tomllib.TOMLDecodeError, UnicodeDecodeError):
            joint = None
    _gl()
    import mujoco
    from PIL import Image
    with tempfile.TemporaryDirectory() as tmp:
        for name, data in mjcf.items():
            p = pathlib.Path(tmp) / name
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(data)
        main = "scene.xml" if "scene.xml" in mjcf else sorted(mjcf)[0]
        m = mujoco.MjModel.from_xml_path(str(pathlib.Path(tmp) / main))
    m.vis.global_.offwidth = max(m.vis.global_.offwidth, width)
    m.vis.global_.offheight = max(m.vis.global_.offheight, height)
    d = mujoco.MjData(m)
    jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, joint) if joint else -1
    if jid < 0:
        slides = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE]
        if not slides:
            raise ValueError(f"{log_path}: the model has no slide joint to replay y_exp on")
        jid = slides[0]
    qadr = int(m.jnt_qposadr[jid])
    cam = mujoco.MjvCamera()
    mujoco.mjv_defaultFreeCamera(m, cam)
    cam.azimuth, cam.elevation = 150.0, -25.0
    cam.distance = 0.55 * cam.distance
    n_frames = max(1, int(math.floor((hi - lo) / speed * fps)) + 1)
    win = (t >= lo) & (t <= hi)
    gap_max = float(np.nanmax(np.abs(gap[win]))) or 1e-6
    mu_max = float(np.nanmax(mu[win])) or 1.0
    frames = []
    ff = None
    if suffix == ".mp4":
        ff = subprocess.Popen(["ffmpeg", "-loglevel", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s",
                               f"{width}x{height + strip_height}", "-r", f"{fps:g}", "-i", "-", "-pix_fmt", "yuv420p",
                               "-vcodec", "libx264", str(out)], stdin=subprocess.PIPE)
    out.parent.mkdir(parents=True, exist_ok=True)
    with mujoco.Renderer(m, height, width) as r:
        for i in range(n_frames):
            t_now = min(hi, lo + i * speed / fps)
            k = min(len(t) - 1, int(np.searchsorted(t, t_now)))
            d.qpos[qadr] = y[k] if math.isfinite(y[k]) else 0.0
            mujoco.mj_forward(m, d)
            r.update_scene(d, camera=cam)
            top = Image.fromarray(r.render())
            frame = Image.new("RGB", (width, height + strip_height))
            frame.paste(top, (0, 0))
            frame.paste(_strip(width, strip_height, t, gap, mu, t_now, lo, hi, gap_max, mu_max), (0, height))
            if ff is not None:
                ff.stdin.write(frame.tobytes())
            else:
                frames.append(frame.convert("P", palette=Image.Palette.ADAPTIVE, colors=128))
    if ff is not None:
        ff.stdin.close()
        if ff.wait() != 0:
            raise ValueError("ffmpeg failed to write the film")
    else:
        frames[0].save(out, save_all=True, append_images=frames[1:], duration=int(round(1000 / fps)), loop=0,
                       optimize=False)
    return {"film": str(out), "frames": n_frames, "fps": fps, "speed": speed, "t0_s": lo, "t1_s": hi,
            "joint": mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, jid)}


def register(subparsers) -> None:
    p = subparsers.add_parser("render", help="render an MJCF scene to PNG, or a run log to a film (headless)",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("model", nargs="?", help="models_mjcf assembly name or MJCF path (scene mode)")
    p.add_argument("--log", metavar="LOG.mcap", default=None, help="replay this run log into a film")
    p.add_argument("-o", "--output", default=None, help="scene.png, or run.gif / run.mp4 with --log")
    p.add_argument("--width", type=int, default=None)
    p.add_argument("--height", type=int, default=None)
    p.add_argument("--azimuth", type=float, default=135.0)
    p.add_argument("--elevation", type=float, default=-25.0)
    p.add_argument("--distance", type=float, default=None)
    p.add_argument("--fps", type=float, default=15.0, help="film frames per second")
    p.add_argument("--speed", type=float, default=1.0, help="rig seconds per film second")
    p.add_argument("--t0", type=float, default=None, help="start of the window [s of rig time]")
    p.add_argument("--t1", type=float, default=None, help="end of the window [s of rig time]")
    p.set_defaults(func=run)


def run(args) -> int:
    try:
        if args.log is not None:
            if args.model is not None:
                raise ValueError("give a MODEL or --log, not both")
            info = render_log(args.log, args.output or "run.gif", fps=args.fps, speed=args.speed, t0=args.t0,
                              t1=args.t1, width=args.width or 640, height=args.height or 360)
            print(f"wrote {info['film']} ({info['frames']} frames at {info['fps']:g} fps, rig time "
                  f"{info['t0_s']:.3f} .. {info['t1_s']:.3f} s, x{info['speed']:g})")
            return 0
        if args.model is None:
            raise ValueError("give a MODEL to render, or --log LOG.mcap for a film")
        out = render_scene(args.model, args.output or "scene.png", args.width or 960, args.height or 540,
                           args.azimuth, args.elevation, args.distance)
    except (ValueError, OSError, RuntimeError) as e:
        print(f"rig render: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0
