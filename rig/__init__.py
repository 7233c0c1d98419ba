"""The rig: what the hybrid-test loop drives, simulated or real.

* :mod:`rig.driver` - the driver interface (lifecycle, ``read``/``write``, :class:`~rig.driver.Status`)
* :mod:`rig.sim` - the simulated rig: MuJoCo model, drives, sensors, scenario events
* :mod:`rig.hil` - the HIL wire protocol, the UDP host driver and the target (``rig serve``)

The rig never imports :mod:`controller` or :mod:`runner`: it does not know
which algorithm drives it.
"""
