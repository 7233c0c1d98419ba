"""rig render: a logged run replayed through the MJCF attached to its log, headless, into a film."""
from __future__ import annotations

import shutil

import numpy as np
import pytest
from PIL import Image

from runner.loop import run_hybrid_test
from testconfig import load_config
from tests.conftest import ROOT


@pytest.fixture(scope="module")
def run_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("film")
    cfg = load_config(ROOT / "configs" / "template.toml", ["run.duration_s=1", "identification.settle_s=0.5",
                                                          "identification.record_s=0.5", "run.name=film"])
    res = run_hybrid_test(cfg, out)
    assert res.stop_reason == "completed"
    return res.log_path


def _rig(argv, capsys):
    from rigcli.main import main
    rc = main(argv)
    return (rc, *capsys.readouterr())


def test_a_film_of_a_run_moves_the_rod_as_the_log_says(run_log, tmp_path, capsys):
    from runlog import read_ticks
    out = tmp_path / "run.gif"
    t = read_ticks(run_log)["t"]
    t1 = float(t[-1])
    rc, so, se = _rig(["render", "--log", run_log, "-o", str(out), "--t0", str(t1 - 0.2), "--t1", str(t1),
                       "--speed", "0.1", "--fps", "20", "--width", "320", "--height", "180"], capsys)
    assert rc == 0, se
    with Image.open(out) as im:
        assert im.n_frames == 41 and im.size == (320, 180 + 110)
        frames = []
        for i in (0, 10, 20):
            im.seek(i)
            frames.append(np.asarray(im.convert("RGB"), dtype=int)[:180])
    # the rod oscillates at 10 Hz: half a period apart (frames 0 and 10) the scene differs; not blank
    assert np.abs(frames[0] - frames[1]).sum() > 0 and frames[0].std() > 10
    assert "41 frames" in so


def test_a_film_needs_a_film_suffix_and_mp4_needs_ffmpeg(run_log, tmp_path, capsys):
    rc, _, se = _rig(["render", "--log", run_log, "-o", str(tmp_path / "x.avi")], capsys)
    assert rc == 2 and ".gif or .mp4" in se
    if shutil.which("ffmpeg") is None:
        rc, _, se = _rig(["render", "--log", run_log, "-o", str(tmp_path / "x.mp4")], capsys)
        assert rc == 2 and "ffmpeg" in se and se.count("\n") == 1
    rc, _, se = _rig(["render", "--log", str(tmp_path / "none.mcap"), "-o", str(tmp_path / "x.gif")], capsys)
    assert rc == 2 and "no such file" in se
