"""Shared fixtures: the numerical study's configuration and its P_gu."""
from __future__ import annotations

import os
import pathlib
import sys
import tomllib

if "DISPLAY" not in os.environ:      # MuJoCo picks its OpenGL backend when it is first imported
    os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from testconfig import load_config  # noqa: E402


@pytest.fixture(scope="session")
def numerical_base() -> dict:
    """configs/numerical_study.toml as a dict (Tables 1-2)."""
    return tomllib.loads((ROOT / "configs" / "numerical_study.toml").read_text())


@pytest.fixture(scope="session")
def numerical_cfg(numerical_base):
    """Build a validated numerical-study configuration with ``--set``-style overrides."""
    def make(*overrides: str) -> dict:
        return load_config(base=numerical_base, overrides=list(overrides))
    return make


@pytest.fixture(scope="session")
def numerical_p_gu(numerical_cfg) -> np.ndarray:
    """P_gu identified on the simulated Table 1 plant with a short identification (5 s)."""
    from runner.loop import run_hybrid_test
    cfg = numerical_cfg("identification.settle_s=3", "identification.record_s=2")
    res = run_hybrid_test(cfg, None, identify_only=True)
    assert res.stop_reason == "completed", res.message
    return np.array(res.p_gu)
