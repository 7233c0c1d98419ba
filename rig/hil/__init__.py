"""Hardware-in-the-loop: the UDP wire protocol, the host driver and the rig emulator.

* :mod:`rig.hil.protocol` - packet layouts and codec (docs/hil-protocol.md)
* :mod:`rig.hil.udp` - :class:`UdpRigDriver`, the host side
* :mod:`rig.hil.target.serve` - ``rig serve``, the target side around any RigDriver
"""
