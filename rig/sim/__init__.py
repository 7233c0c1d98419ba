"""The simulated rig: an MJCF model, its drive and its sensors behind the driver interface."""
from rig.sim.rig import SimRig, make_sim_rig, mjcf_files

__all__ = ["SimRig", "make_sim_rig", "mjcf_files"]
