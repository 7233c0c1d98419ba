"""``rig calibrate LOG.mcap [LOG.mcap ...]``: fit the simulated rig to a rig's logs; write the twin and a report.

Usage::

    rig calibrate LOG.mcap [LOG.mcap ...] [--model linear_rig] [--config FILE] [--set KEY=VALUE ...]
                  [--params NAME,NAME,... | --params FILE.toml] [--out DIR] [--workers N] [--quick]

Each log's demand ``u`` is replayed through the simulated rig from rest; its
position and force, through the host's sensor models, are compared with the
logged ``y_exp`` and ``force`` (``twin.fit``). The rig to start from is
``--config`` (with ``--set``), else the first log's own configuration;
``--model`` (a models_mjcf assembly or an MJCF path) replaces its model. The
parameters are named as scenario targets (``drive.kp_pos``,
``actuator.guide_friction.lugre_coulomb``, ``tendon.spring_*.stiffness``,
``sensor.force.delay_s``; default: ``twin.params.DEFAULT_PARAMS``), on the
command line or in a TOML file (``[calibrate] params = [...]``, optional
``[calibrate.bounds] "name" = [low, high]``).

Writes to ``--out`` (default ``out/calibrate``): the twin's model folder
``<assembly>/`` (Menagerie shape; its README states the fitted values, their
95 % intervals and the logs), ``calibrated.toml`` (the drive and sensor keys),
``report.md`` with ``fit_<log>.png``, ``correlation.png``, ``parameters.png``,
and ``calibration.json``. docs/calibration.md says which excitation
identifies what.

Exit status: 0 done; 2 bad input (a log without the needed channels, a log of
another model, an unknown parameter: one line naming it), nothing written.
"""
from __future__ import annotations

import argparse
import sys

__all__ = ["register", "run", "main"]

_PROG = "rig calibrate"


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("logs", nargs="+", metavar="LOG.mcap", help="run logs: rig excite's, or rig run's")
    p.add_argument("--model", default=None, help="models_mjcf assembly or MJCF path to start from "
                                                 "(default: the start configuration's rig.model)")
    p.add_argument("--config", metavar="FILE", default=None,
                   help="the rig to start from (TOML; default: the first log's own configuration)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override a key of the start configuration, repeatable")
    p.add_argument("--params", default=None, metavar="NAMES|FILE.toml",
                   help="the parameters to fit: comma-separated names, or a TOML file "
                        "([calibrate] params = [...], [calibrate.bounds])")
    p.add_argument("--out", default="out/calibrate", help="output folder (default: %(default)s)")
    p.add_argument("--workers", type=int, default=1, help="threads for the simulations (default: 1)")
    p.add_argument("--cutoff-hz", type=float, default=150.0,
                   help="the residual's band: low pass [Hz] (default: %(default)s)")
    p.add_argument("--quick", action="store_true", help="fewer least-squares rounds (tests)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``calibrate`` to the ``rig`` command line."""
    p = subparsers.add_parser("calibrate", help="fit the simulated rig to logs: the digital twin",
                              description=__doc__.split("\n\n")[0])
    _add_arguments(p)
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    """``rig calibrate``: returns the exit status."""
    from twin.fit import FitOptions
    from twin.pipeline import CalibrationError, calibrate_logs
    from twin.report import fmt

    if args.workers < 1:
        print(f"{_PROG}: error: --workers: must be >= 1, got {args.workers}", file=sys.stderr)
        return 2
    if not args.cutoff_hz > 0:
        print(f"{_PROG}: error: --cutoff-hz: must be > 0, got {args.cutoff_hz}", file=sys.stderr)
        return 2
    opt = FitOptions(workers=args.workers, cutoff_hz=args.cutoff_hz, max_rounds=2 if args.quick else 3,
                     max_nfev=10 if args.quick else 15)
    say = (lambda s: None) if args.quiet else (lambda s: print(f"{_PROG}: {s}", file=sys.stderr, flush=True))
    try:
        res = calibrate_logs(args.logs, args.out, model=args.model, config=args.config, overrides=args.overrides,
                             params=args.params, options=opt, progress=say)
    except CalibrationError as e:
        print(f"{_PROG}: error: {e}", file=sys.stderr)
        return 2
    cal = res.calibration
    print(f"{'parameter':44s} {'unit':8s} {'start':>11s} {'fitted':>11s}  95 % interval")
    for s in cal.specs:
        lo, hi = cal.interval[s.name]
        flag = "" if cal.identifiable[s.name] else f"  NOT IDENTIFIABLE: {cal.reason[s.name]}"
        print(f"{s.name:44s} {s.unit:8s} {fmt(s.start):>11s} {fmt(cal.values[s.name]):>11s}  "
              f"[{fmt(lo)}, {fmt(hi)}]{flag}")
    for k, d in cal.derived.items():
        print(f"{k:44s} {d['unit']:8s} {fmt(d['start']):>11s} {fmt(d['value']):>11s}  +/- {fmt(d['ci'], 3)}")
    print(f"twin: {res.scene}  fragment: {res.fragment}")
    print(f"report: {res.report}  ({cal.nfev} simulations, {cal.wall_s:.1f} s)")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog=_PROG, description=__doc__.split("\n\n")[0])
    _add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
