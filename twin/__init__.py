"""The digital twin: the simulated rig calibrated to a rig's logs.

* :mod:`twin.params` - the fitted parameters: names (a scenario event's targets), units, bounds
* :mod:`twin.logs` - reading the logs a calibration fits (demand, position, force on the rig's clock)
* :mod:`twin.replay` - a log's demand through the simulated rig; the host's sensor models after it
* :mod:`twin.fit` - the least-squares fit, its confidence intervals and correlations
* :mod:`twin.signals` - the identification runs a lab does on its rig (chirp, multi-sine, slow stroke)
* :mod:`twin.excite` - running them on a rig (simulated or HIL) into a log
* :mod:`twin.write` - the calibrated model folder (Menagerie shape) and the configuration fragment
* :mod:`twin.report` - the report: overlays, residuals, correlation, what is not identifiable

Imports ``rig``, ``runlog``, ``testconfig``, ``models_mjcf`` (and ``tickjit``), never the
controller or the runner. docs/calibration.md says which excitation identifies what.
"""
