"""The live view (--live): a Foxglove WebSocket client sees the run's ticks, events and the 3D rig while it runs,
with the log's own field names, shapes and values; the shipped layout reads only paths a real log has."""
from __future__ import annotations

import asyncio
import json
import struct
import threading
import time

import numpy as np
import pytest

from runlog import read_json_channel, read_ticks
from runlog.layout import SHIPPED, layout_json, message_paths
from runlog.live import LiveView, parse_address
from runner.loop import run_hybrid_test
from testconfig import load_config
from tests.conftest import ROOT

SHORT = ["run.duration_s=2", "identification.settle_s=0.5", "identification.record_s=0.5", "run.name=live"]


class Client:
    """A minimal Foxglove WebSocket client (subprotocol foxglove.sdk.v1): subscribes to every channel."""

    def __init__(self, port: int, seconds: float):
        self.port, self.seconds = port, seconds
        self.topics: dict[int, str] = {}
        self.schemas: dict[str, str] = {}
        self.messages: dict[str, list[bytes]] = {}
        self.subscribed = threading.Event()
        self.thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)
        self.thread.start()

    async def _run(self):
        import websockets
        async with websockets.connect(f"ws://127.0.0.1:{self.port}", subprotocols=["foxglove.sdk.v1"]) as ws:
            chans: dict[int, str] = {}
            done: set[int] = set()
            t_end = time.monotonic() + self.seconds
            while time.monotonic() < t_end:
                try:
                    m = await asyncio.wait_for(ws.recv(), 0.1)
                except websockets.ConnectionClosed:   # the server stopped: the run is over
                    return
                except asyncio.TimeoutError:
                    new = [c for c in chans if c not in done]
                    if new:                  # one subscribe for what was advertised, once it is quiet
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": c, "channelId": c} for c in new]}))
                        done.update(new)
                        self.topics.update({c: chans[c] for c in new})
                        if {"/hybrid/tick", "/events", "/rig/scene"} <= set(self.topics.values()):
                            self.subscribed.set()
                    continue
                if isinstance(m, str):
                    o = json.loads(m)
                    if o.get("op") == "advertise":
                        for ch in o["channels"]:
                            chans[ch["id"]] = ch["topic"]
                            self.schemas[ch["topic"]] = ch.get("schemaName", "")
                elif m[0] == 1:
                    _, sid, _ = struct.unpack_from("<BIQ", m)
                    self.messages.setdefault(self.topics.get(sid), []).append(bytes(m[13:]))


def test_a_client_sees_the_run_while_it_runs(tmp_path):
    cfg = load_config(ROOT / "configs" / "template.toml", SHORT)
    with LiveView(port=0, rate_hz=200) as live:
        client = Client(live.port, seconds=30)
        # the tick and scene channels appear with the run: announce them with a first (empty) run
        from runner.build import build_controller, tick_fields
        live.start_run(tick_fields(build_controller(cfg).layout), "warm-up",
                       str(ROOT / "models_mjcf" / "linear_rig" / "scene.xml"), "stroke")
        assert client.subscribed.wait(10), client.topics
        res = run_hybrid_test(cfg, tmp_path, live=live)
        live.flush()
        time.sleep(0.5)
        assert live.dropped == 0
    client.thread.join(5)
    assert res.stop_reason == "completed"
    ticks = [json.loads(b) for b in client.messages.get("/hybrid/tick", [])]
    assert len(ticks) >= 10, len(ticks)
    log = read_ticks(res.log_path)
    assert set(ticks[-1]) == set(log)                          # the log's fields ...
    for name, col in log.items():                              # ... and shapes: scalar for size 1
        assert isinstance(ticks[-1][name], float) == (np.ndim(col) == 1), name
    last = ticks[-1]
    k = int(np.argmin(np.abs(log["t"] - last["t"])))
    assert log["t"][k] == last["t"] and log["gap"][k] == last["gap"] and log["mu"][k] == last["mu"]
    kinds = [json.loads(b)["kind"] for b in client.messages.get("/events", [])]
    assert {"start", "phase", "end"} <= set(kinds)
    assert len(client.messages.get("/rig/scene", [])) >= 5 and client.schemas["/rig/scene"] == "foxglove.SceneUpdate"


def test_the_shipped_layout_reads_only_what_a_log_has(tmp_path):
    assert SHIPPED.read_text() == layout_json(1), "docs/foxglove/rtht-rig.json is stale: python -m runlog.layout -o it"
    cfg = load_config(ROOT / "configs" / "template.toml", SHORT)
    res = run_hybrid_test(cfg, tmp_path)
    log = read_ticks(res.log_path)
    paths = message_paths(SHIPPED.read_text())
    assert len(paths) >= 8
    for topic, field in paths:
        if topic == "/hybrid/tick":
            assert field in log and np.ndim(log[field]) == 1, field      # one interface DOF: scalars
        else:
            assert topic == "/events" and read_json_channel(res.log_path, "/events")


@pytest.mark.parametrize("text, want", [(None, ("127.0.0.1", 8765)), ("9000", ("127.0.0.1", 9000)),
                                        ("0.0.0.0:0", ("0.0.0.0", 0))])
def test_live_addresses(text, want):
    assert parse_address(text) == want


@pytest.mark.parametrize("text", ["host:x", "70000"])
def test_a_bad_live_address_names_it(text):
    with pytest.raises(ValueError, match="--live"):
        parse_address(text)
