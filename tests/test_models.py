"""Every assembly in models_mjcf/ keeps the Menagerie shape and steps cleanly.

The folders are discovered, not listed: a new assembly is checked as soon as
it exists.
"""
from __future__ import annotations

import re

import mujoco
import numpy as np
import pytest

from models_mjcf import MODELS_DIR, available_models, model_path

FOLDERS = sorted(p for p in MODELS_DIR.iterdir()
                 if p.is_dir() and not p.name.startswith(("_", ".")))
REQUIRED_FILES = ("{name}.xml", "scene.xml", "README.md", "LICENSE", "CHANGELOG.md")
#: names that code outside the model layer relies on (rig_sim/sim.py, the drives)
REQUIRED_SENSORS = ("load_cell", "encoder")
REQUIRED_JOINTS = ("stroke",)


def test_there_are_models():
    assert FOLDERS, f"no assembly folders in {MODELS_DIR}"


@pytest.mark.parametrize("folder", FOLDERS, ids=lambda p: p.name)
def test_folder_has_the_menagerie_shape(folder):
    missing = [f.format(name=folder.name) for f in REQUIRED_FILES
               if not (folder / f.format(name=folder.name)).is_file()]
    assert not missing, f"models_mjcf/{folder.name}/ lacks {missing}"
    for f in ("README.md", "LICENSE", "CHANGELOG.md"):
        assert (folder / f).read_text().strip(), f"models_mjcf/{folder.name}/{f} is empty"
    assert folder.name in available_models()
    assert model_path(folder.name) == folder / "scene.xml"


@pytest.mark.parametrize("folder", FOLDERS, ids=lambda p: p.name)
def test_assembly_states_its_physics_step_and_integrator(folder):
    text = (folder / f"{folder.name}.xml").read_text()
    opt = re.search(r"<option\b[^>]*>", text)
    assert opt, f"{folder.name}.xml has no <option> element"
    assert "timestep=" in opt.group(0) and "integrator=" in opt.group(0), \
        f"{folder.name}.xml: <option> must set timestep and integrator explicitly, got {opt.group(0)}"
    assert "SI" in text, f"{folder.name}.xml: state the units (SI) in the header comment"


def _has(m, obj, name):
    return mujoco.mj_name2id(m, obj, name) >= 0


@pytest.mark.parametrize("folder", FOLDERS, ids=lambda p: p.name)
def test_names_that_code_relies_on(folder):
    for path in (folder / f"{folder.name}.xml", folder / "scene.xml"):
        m = mujoco.MjModel.from_xml_path(str(path))
        for s in REQUIRED_SENSORS:
            assert _has(m, mujoco.mjtObj.mjOBJ_SENSOR, s), f"{path.name}: no sensor '{s}'"
        for j in REQUIRED_JOINTS:
            assert _has(m, mujoco.mjtObj.mjOBJ_JOINT, j), f"{path.name}: no joint '{j}'"
        # the load cell is a force sensor on a site of a welded body (no joint of its own)
        sid = m.sensor("load_cell").id
        assert m.sensor_type[sid] == mujoco.mjtSensor.mjSENS_FORCE
        body = m.site_bodyid[m.sensor_objid[sid]]
        assert m.body_jntnum[body] == 0, "the load-cell body must be welded to its parent"
        # the encoder measures the stroke
        eid = m.sensor("encoder").id
        assert m.sensor_type[eid] == mujoco.mjtSensor.mjSENS_JOINTPOS
        assert m.sensor_objid[eid] == m.joint("stroke").id
        assert m.jnt_type[m.joint("stroke").id] == mujoco.mjtJoint.mjJNT_SLIDE


def _warnings(d) -> dict:
    return {k: d.warning[int(w)].number for k, w in mujoco.mjtWarning.__members__.items()
            if k != "mjNWARNING" and d.warning[int(w)].number}


def _random_steps(m, seconds: float, seed: int = 0):
    """Step ``m`` under random controls held for 10 ms each, within ctrlrange (unlimited: +/-0.02, the
    stroke scale); return the data and the (qpos, sensordata) of every step."""
    d = mujoco.MjData(m)
    rng = np.random.default_rng(seed)
    lo = np.full(m.nu, -0.02)
    hi = np.full(m.nu, 0.02)
    for a in range(m.nactuator):
        n = int(m.actuator_ctrlnum[a])
        if n and m.actuator_ctrllimited[a]:
            adr = int(m.actuator_ctrladr[a])
            lo[adr:adr + n], hi[adr:adr + n] = m.actuator_ctrlrange[a]
    hold = max(1, int(round(0.01 / m.opt.timestep)))
    n_steps = int(round(seconds / m.opt.timestep))
    traj = np.empty((n_steps, m.nq + m.nsensordata))
    for i in range(n_steps):
        if i % hold == 0:
            d.ctrl[:] = rng.uniform(lo, hi)
        mujoco.mj_step(m, d)
        traj[i, :m.nq], traj[i, m.nq:] = d.qpos, d.sensordata
    return d, traj


@pytest.mark.parametrize("folder", FOLDERS, ids=lambda p: p.name)
def test_scene_steps_one_second_under_random_control_without_warnings(folder):
    m = mujoco.MjModel.from_xml_path(str(folder / "scene.xml"))
    d, _ = _random_steps(m, 1.0)
    assert d.time == pytest.approx(1.0, abs=m.opt.timestep)
    assert not _warnings(d), f"{folder.name}: MuJoCo warnings {_warnings(d)}"
    assert np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel)) and np.all(np.isfinite(d.act))
    assert np.all(np.isfinite(d.sensordata))


_SKIPS = mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT


@pytest.mark.parametrize("folder", FOLDERS, ids=lambda p: p.name)
def test_disabled_contacts_and_constraints_only_skip_work(folder):
    """An assembly that turns contacts or constraints off (to step faster) has none to lose: stepped with
    the flags back on, the same trajectory (and no contact or constraint row on the way). A limit, a
    friction loss or a contact added to such a model fails here, not silently in a study."""
    m = mujoco.MjModel.from_xml_path(str(folder / "scene.xml"))
    if not m.opt.disableflags & _SKIPS:
        pytest.skip(f"{folder.name} steps contacts and constraints")
    on = mujoco.MjModel.from_xml_path(str(folder / "scene.xml"))
    on.opt.disableflags &= ~_SKIPS
    _, fast = _random_steps(m, 0.5)
    d_on, full = _random_steps(on, 0.5)
    assert d_on.ncon == 0 and d_on.nefc == 0, f"{folder.name}: {d_on.ncon} contacts, {d_on.nefc} constraint rows"
    np.testing.assert_allclose(fast, full, rtol=1e-12, atol=1e-15)
