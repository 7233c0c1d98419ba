"""``rig excite``: the identification runs a lab does on its rig (chirp, multi-sine, slow stroke), into logs.

Usage::

    rig excite [--config FILE] [--set KEY=VALUE ...] [--hil udp://HOST:PORT]
               [--signal chirp|multisine|stroke|all] [--amplitude-mm A] [--duration-s T]
               [--f0-hz F0] [--f1-hz F1] [--freq-hz F] [--quick] [--out DIR]

Each signal (``twin.signals``) drives the rig of the configuration (default
``configs/validation.toml``: the simulated linear rig; ``--hil`` a target
through ``rig/hil/udp.py``) from rest and back to rest, and writes
``DIR/excite_<signal>.mcap`` (default ``out/excite``), which ``rig calibrate``
reads. The demand is checked against the rig's limits before anything moves
(``rig.limits.position_m``, the drive's stroke, ``safety.position_m``; the
velocity limits). A host interlock ramps the demand to the centre; a lost
HIL link or a rig interlock ends the run in the rig's safe state; the log is
closed readable in every case.

Exit status: 0 every run completed; 1 a run stopped safely before its end;
3 a run ended on an error; 2 nothing ran (a bad configuration or signal).
"""
from __future__ import annotations

import argparse
import pathlib
import sys

__all__ = ["register", "run", "main"]

_PROG = "rig excite"
_DEFAULT_CONFIG = pathlib.Path(__file__).resolve().parents[1] / "configs" / "validation.toml"
EXIT = {"completed": 0, "safety": 1, "interlock": 1, "interrupted": 1, "error": 3}


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", default=None,
                   help="the rig (TOML: [run] dt, [rig], [safety]; default configs/validation.toml)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override a configuration key, repeatable")
    p.add_argument("--hil", metavar="udp://HOST:PORT", default=None, help="drive a HIL target instead")
    p.add_argument("--signal", default="all", choices=("chirp", "multisine", "stroke", "all"),
                   help="which run (default: all three)")
    p.add_argument("--amplitude-mm", type=float, default=None, help="demand amplitude [mm] (peak)")
    p.add_argument("--duration-s", type=float, default=None, help="length of the signal [s]")
    p.add_argument("--f0-hz", type=float, default=None, help="chirp / multi-sine: lowest frequency [Hz]")
    p.add_argument("--f1-hz", type=float, default=None, help="chirp / multi-sine: highest frequency [Hz]")
    p.add_argument("--freq-hz", type=float, default=None, help="stroke: triangle frequency [Hz]")
    p.add_argument("--quick", action="store_true", help="the short runs (tests)")
    p.add_argument("--out", default="out/excite", help="folder of the logs (default: %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``excite`` to the ``rig`` command line."""
    p = subparsers.add_parser("excite", help="identification runs (chirp, multi-sine, slow stroke) into logs",
                              description=__doc__.split("\n\n")[0])
    _add_arguments(p)
    p.set_defaults(func=run)
    return p


def _signal_kwargs(name: str, args) -> dict:
    from twin.signals import FULL, QUICK
    kw = dict((QUICK if args.quick else FULL)[name])
    if args.amplitude_mm is not None:
        kw["amplitude_m"] = args.amplitude_mm * 1e-3
    if args.duration_s is not None:
        kw["duration_s"] = args.duration_s
    if name in ("chirp", "multisine"):
        if args.f0_hz is not None:
            kw["f0_hz"] = args.f0_hz
        if args.f1_hz is not None:
            kw["f1_hz"] = args.f1_hz
    elif args.freq_hz is not None:
        kw["freq_hz"] = args.freq_hz
    return kw


def run(args) -> int:
    """``rig excite``: returns the exit status."""
    from testconfig import ConfigError, hil_overrides, load_config
    from twin.excite import run_excitation
    from twin.signals import SIGNALS, check_demand, make_signal

    try:
        cfg = load_config(args.config or _DEFAULT_CONFIG, list(args.overrides) + hil_overrides(args.hil))
        names = SIGNALS if args.signal == "all" else (args.signal,)
        sigs = [make_signal(n, cfg.run.dt, **_signal_kwargs(n, args)) for n in names]
        for s in sigs:
            check_demand(s, cfg)
    except (ConfigError, ValueError) as e:
        print(f"{_PROG}: error: {e}", file=sys.stderr)
        return 2
    out = pathlib.Path(args.out)
    worst = 0
    for s in sigs:
        path = out / f"excite_{s.name}.mcap"
        if not args.quiet:
            print(f"{_PROG}: {s.name}: {s.duration_s:.2f} s, peak {s.peak_m * 1e3:.3g} mm, "
                  f"{s.peak_velocity_m_s:.3g} m/s -> {path}", file=sys.stderr, flush=True)
        try:
            res = run_excitation(cfg, s, path)
        except ValueError as e:
            print(f"{_PROG}: error: {e}", file=sys.stderr)
            return 2
        code = EXIT.get(res.stop_reason, 3)
        worst = max(worst, code)
        print(f"{s.name}: {res.stop_reason} ({res.message}), {res.ticks} ticks, {res.wall_s:.1f} s -> {res.path}")
        if code:
            break               # the rig stopped: no further run
    return worst


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog=_PROG, description=__doc__.split("\n\n")[0])
    _add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
