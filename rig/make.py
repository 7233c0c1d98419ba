"""Which rig a test drives is chosen by its configuration: ``rig.kind``.

``"sim"`` is the embedded simulated rig (:class:`rig.sim.compiled.CompiledSimRig`, or
with ``RTHT_NO_JIT=1`` its readable reference :class:`rig.sim.SimRig`), ``"udp"``
a HIL target at ``rig.url`` (:class:`rig.hil.udp.UdpRigDriver`). Both are
:class:`~rig.driver.RigDriver` implementations; nothing else needs to know
which one runs.
"""
from __future__ import annotations

from rig.driver import RigDriver

__all__ = ["make_driver", "KINDS"]

#: the implementation of each ``rig.kind``
KINDS = {"sim": "rig.sim.rig:SimRig", "udp": "rig.hil.udp:UdpRigDriver"}


def make_driver(config, seed: int | None = None, compiled: bool | None = None) -> RigDriver:
    """The (unconfigured) rig of a test configuration (:class:`testconfig.schema.TestConfig`).

    Parameters
    ----------
    config : the test's configuration; ``config.rig.kind`` picks the driver.
    seed : seed of the simulated rig's noise (default ``config.run.seed``).
    compiled : the simulated rig compiled (default: unless ``RTHT_NO_JIT=1``) or its reference.
    """
    rig = config.rig
    if rig.kind == "sim":
        import tickjit
        if tickjit.enabled() if compiled is None else compiled:   # the implementation, or the reference
            from rig.sim.compiled import CompiledSimRig as Sim
        else:
            from rig.sim.rig import SimRig as Sim
        return Sim(rig, dt=config.run.dt, seed=config.run.seed if seed is None else seed)
    if rig.kind == "udp":
        from rig.hil.udp import UdpRigDriver
        # the target refuses a session whose control period differs from the configuration's
        return UdpRigDriver(rig.url, dt=config.run.dt)
    raise ValueError(f"rig.kind: unknown rig kind {rig.kind!r} (known: {', '.join(KINDS)})")
