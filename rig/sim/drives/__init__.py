"""Drive models: what sits between the position demand and the MuJoCo actuators.

* :mod:`rig.sim.drives.base` - the :class:`Drive` interface
* :mod:`rig.sim.drives.direct` - the demand straight to a position actuator (the numerical case)
* :mod:`rig.sim.drives.cascaded` - the cascaded P/PI/PI drive of the linear motor (section 5)
"""
from __future__ import annotations

from rig.sim.drives.base import Drive
from rig.sim.drives.cascaded import CascadedDrive
from rig.sim.drives.direct import DirectDrive

__all__ = ["Drive", "DirectDrive", "CascadedDrive", "DRIVES", "make_drive"]

#: the drive class of each ``rig.drive`` kind
DRIVES = {"direct": DirectDrive, "cascaded": CascadedDrive}


def make_drive(kind: str, params=None) -> Drive:
    """The drive of kind ``kind`` with ``params`` (its parameter record, a table of values, or None)."""
    try:
        cls = DRIVES[kind]
    except KeyError:
        raise ValueError(f"rig.drive: unknown drive '{kind}' (known: {', '.join(map(repr, DRIVES))})") from None
    if params is None or isinstance(params, dict):
        return cls(**(params or {}))
    return cls(params)
