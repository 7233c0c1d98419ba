"""The runner: builds a hybrid test from its configuration, runs the loop, paces it, computes the metrics.

The only package that sees :mod:`controller`, :mod:`rig` and :mod:`runlog` together.
"""
