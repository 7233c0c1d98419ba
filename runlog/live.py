"""The live view: a run's tick channel and events streamed to Foxglove over its WebSocket protocol.

:class:`LiveView` starts a Foxglove WebSocket server (``foxglove-sdk``,
on its own :class:`foxglove.Context`, so nothing else of the process is
published) and advertises the same topics, field names and shapes as the
run's MCAP log: ``/hybrid/tick`` (JSON, one object per published tick,
a scalar for a size-1 field and a list otherwise, as the log's ``ros2msg``
schema), ``/events`` (the log's event objects) and, when a model is given,
``/rig/scene`` (a ``foxglove.SceneUpdate`` of the model's geoms at the
measured position), so one layout (``docs/foxglove/rtht-rig.json``) opens
a live run and a recorded log alike.

It never blocks the tick: the loop hands over the last row of a block
(:meth:`rows`) at most ``rate_hz`` times per second of wall time (what a
browser draws), as a copy into a queue; a daemon thread serializes and
publishes. When the queue is full (a slow client, a busy machine) the row is
dropped and counted (:attr:`dropped`), never waited for. Off by default:
the loop does none of this unless a :class:`LiveView` is given.
"""
from __future__ import annotations

import math
import queue
import threading
import time
from collections.abc import Sequence

import numpy as np

from runlog.fields import DEFAULT_TOPIC, Field

__all__ = ["LiveView", "EVENTS_TOPIC", "SCENE_TOPIC", "parse_address"]

EVENTS_TOPIC = "/events"
SCENE_TOPIC = "/rig/scene"
_STOP = object()


def parse_address(text: str | None, default_port: int = 8765) -> tuple[str, int]:
    """``[HOST:]PORT`` (or empty) as ``(host, port)``; ValueError naming the text when malformed."""
    if not text:
        return "127.0.0.1", default_port
    host, _, port = str(text).rpartition(":")
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"--live {text!r}: expected [HOST:]PORT") from None
    if not 0 <= p <= 65535:
        raise ValueError(f"--live {text!r}: port must be 0..65535")
    return host or "127.0.0.1", p


def _tick_schema(fields: Sequence[Field]) -> dict:
    props = {}
    for f in fields:
        if f.size == 1:
            props[f.name] = {"type": "number", "description": f"{f.unit}, {f.description}"}
        else:
            props[f.name] = {"type": "array", "items": {"type": "number"}, "minItems": f.size, "maxItems": f.size,
                             "description": f"{f.unit}, {f.description}"}
    return {"title": "rtht_rig/msg/HybridTick", "type": "object", "properties": props}


_EVENT_SCHEMA = {"title": "rtht_rig.Event", "type": "object",
                 "properties": {"t": {"type": "number"}, "kind": {"type": "string"},
                                "message": {"type": "string"}, "data": {"type": "object"}}}


class _Scene:
    """The model's box, cylinder, capsule and sphere geoms as a SceneUpdate at given joint positions."""

    def __init__(self, mjcf_path: str, position_joint: str | None):
        import mujoco
        self.mj = mujoco
        self.m = mujoco.MjModel.from_xml_path(str(mjcf_path))
        self.d = mujoco.MjData(self.m)
        jid = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_JOINT, position_joint) if position_joint else -1
        if jid < 0 and self.m.njnt:
            jid = 0
        self.qadr = int(self.m.jnt_qposadr[jid]) if jid >= 0 else None

    def update(self, position_m: float, t_ns: int):
        from foxglove.messages import (Color, CubePrimitive, CylinderPrimitive, Pose, Quaternion, SceneEntity,
                                       SceneUpdate, SpherePrimitive, Timestamp, Vector3)
        mj, m, d = self.mj, self.m, self.d
        if self.qadr is not None and math.isfinite(position_m):
            d.qpos[self.qadr] = position_m
        mj.mj_kinematics(m, d)
        cubes, cyls, spheres = [], [], []
        for g in range(m.ngeom):
            typ = m.geom_type[g]
            size = m.geom_size[g]
            p = d.geom_xpos[g]
            q = np.empty(4)
            mj.mju_mat2Quat(q, d.geom_xmat[g])
            pose = Pose(position=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                        orientation=Quaternion(w=float(q[0]), x=float(q[1]), y=float(q[2]), z=float(q[3])))
            r, gg, b, a = (float(x) for x in m.geom_rgba[g])
            color = Color(r=r, g=gg, b=b, a=a)
            if typ == mj.mjtGeom.mjGEOM_BOX:
                cubes.append(CubePrimitive(pose=pose, size=Vector3(x=2 * size[0], y=2 * size[1], z=2 * size[2]),
                                           color=color))
            elif typ in (mj.mjtGeom.mjGEOM_CYLINDER, mj.mjtGeom.mjGEOM_CAPSULE):
                cyls.append(CylinderPrimitive(pose=pose, size=Vector3(x=2 * size[0], y=2 * size[0], z=2 * size[1]),
                                              bottom_scale=1.0, top_scale=1.0, color=color))
            elif typ == mj.mjtGeom.mjGEOM_SPHERE:
                spheres.append(SpherePrimitive(pose=pose, size=Vector3(x=2 * size[0], y=2 * size[0], z=2 * size[0]),
                                               color=color))
        ts = Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)
        return SceneUpdate(entities=[SceneEntity(timestamp=ts, frame_id="world", id="rig", cubes=cubes,
                                                 cylinders=cyls, spheres=spheres)])


class LiveView:
    """A Foxglove WebSocket server for one or more runs (see the module docstring).

    Parameters
    ----------
    host, port : where to listen (port 0: any free port, :attr:`port` tells which).
    rate_hz : ticks published per second of wall time, at most.
    queue_size : rows waiting for the publisher thread, at most (more are dropped).

    Attributes
    ----------
    port : the port listened on.
    published, dropped : ticks published, and dropped for a full queue.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, rate_hz: float = 60.0, queue_size: int = 256):
        import foxglove
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        self._fg = foxglove
        self._ctx = foxglove.Context()
        self.server = foxglove.start_server(name="rtht-rig", host=host, port=port, context=self._ctx)
        self.port = int(self.server.port)
        self.host = host
        self.period_s = 1.0 / rate_hz
        self._events = foxglove.Channel(EVENTS_TOPIC, schema=_EVENT_SCHEMA, context=self._ctx)
        self._tick = None
        self._scene_ch = None
        self._scene = None
        self._fields: list[Field] = []
        self._q: queue.Queue = queue.Queue(maxsize=queue_size)
        self._next = 0.0
        self.published = 0
        self.dropped = 0
        self._thread = threading.Thread(target=self._publish, name="live-view", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    # -- the loop's side (cheap, never waits) ----------------------------------------
    def start_run(self, fields: Sequence[Field], name: str = "", mjcf_path: str | None = None,
                  position_joint: str | None = None) -> None:
        """A run begins: its tick fields (the log's), and the model to draw (optional)."""
        fields = list(fields)
        if fields != self._fields or self._tick is None:
            if self._tick is not None:
                self._tick.close()
            self._tick = self._fg.Channel(DEFAULT_TOPIC, schema=_tick_schema(fields), context=self._ctx)
            self._fields = fields
        self._offsets = []
        o = 0
        for f in fields:
            self._offsets.append((f.name, o, f.size))
            o += f.size
        self._scene = None
        if mjcf_path:
            try:
                self._scene = _Scene(mjcf_path, position_joint)
            except Exception:            # noqa: BLE001 - no 3D view is no reason to stop a test
                self._scene = None
            if self._scene is not None and self._scene_ch is None:
                from foxglove.channels import SceneUpdateChannel
                self._scene_ch = SceneUpdateChannel(SCENE_TOPIC, context=self._ctx)
        self._next = 0.0
        self.event(0.0, "live", f"run '{name}' on the live view", {})

    def rows(self, rows: np.ndarray) -> None:
        """A block of tick rows was recorded: hand over its last row if one is due (never waits)."""
        if not len(rows):
            return
        now = time.perf_counter()
        if now < self._next:
            return
        self._next = now + self.period_s
        self._put(("row", rows[-1].copy()))

    def event(self, t: float, kind: str, message: str, data: dict | None = None) -> None:
        """An entry of the run's ``/events`` (always published, never waits)."""
        self._put(("event", {"t": float(t), "kind": str(kind), "message": str(message), "data": data or {}}))

    def _put(self, item) -> None:
        try:
            self._q.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    # -- the publisher thread --------------------------------------------------------
    def _publish(self) -> None:
        while True:
            item = self._q.get()
            if item is _STOP:
                return
            try:
                kind, obj = item
                if kind == "event":
                    self._events.log(obj, log_time=int(obj["t"] * 1e9))
                    continue
                row = obj
                msg = {}
                for name, o, size in self._offsets:
                    if size == 1:
                        v = float(row[o])
                        msg[name] = v if math.isfinite(v) else None
                    else:
                        msg[name] = [float(x) if math.isfinite(x) else None for x in row[o:o + size]]
                t_ns = int(round(msg.get("t", 0.0) * 1e9)) if msg.get("t") is not None else 0
                if self._tick is not None:
                    self._tick.log(msg, log_time=t_ns)
                    self.published += 1
                if self._scene is not None and self._scene_ch is not None:
                    y = msg.get("y_exp")
                    y0 = y if isinstance(y, float) else (y[0] if y else float("nan"))
                    self._scene_ch.log(self._scene.update(y0 if y0 is not None else float("nan"), t_ns), log_time=t_ns)
            except Exception:            # noqa: BLE001 - the live view must never take the test down
                self.dropped += 1

    def flush(self, timeout_s: float = 2.0) -> None:
        """Wait until the queue is empty (for tests and the end of a run)."""
        t_end = time.monotonic() + timeout_s
        while not self._q.empty() and time.monotonic() < t_end:
            time.sleep(0.005)

    def close(self) -> None:
        """Publish what is queued, stop the thread and the server."""
        self.flush()
        try:
            self._q.put(_STOP, timeout=1.0)
        except queue.Full:
            pass
        self._thread.join(timeout=2.0)
        self.server.stop()

    def __enter__(self) -> "LiveView":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
