"""``rig run CONFIG.toml``: one hybrid test from a configuration file, with its log and a verdict.

Usage::

    rig run CONFIG.toml [--set KEY=VALUE ...] [--out DIR] [--realtime] [--hil udp://HOST:PORT]
                        [--live [HOST:]PORT]

The test is the file's: the identification phase (unless P_gu comes from a
file or the configuration), a rest, the adaptation phase. Everything that can
be checked before the first tick is (the configuration, the model, the drive,
the scenario targets, P_gu's source): a failure is one line and status 2. A
progress line shows on stderr, the MCAP log goes to ``--out`` (default
``out/<run.name>/``) and the verdict to stdout: how the run ended, time to
stability, final and peak gap against the virtual component's own
amplitude, energy outflow, final mu, and the outcome (synchronized: final
gap <= 5 % of y_amp^VIR; stable; stopped safely; unsafe). Its figures are the run's metrics
(:mod:`runner.metrics`), the same ``rig log summary`` computes from the log.

Exit status: 0 the test completed; 1 it stopped before the end in a safe
state (a divergence, a host or rig interlock, Ctrl-C: the verdict says
which); 3 it ended on an error (e.g. a lost HIL target) after which the safe
state is not confirmed; 2 nothing ran (a bad configuration).
"""
from __future__ import annotations

import argparse
import pathlib
import sys
import time

__all__ = ["register", "run", "main", "verdict_lines", "EXIT"]

_PROG = "rig run"
#: exit status by how the run ended
EXIT = {"completed": 0, "diverged": 1, "safety": 1, "interlock": 1, "interrupted": 1, "error": 3}


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", metavar="CONFIG.toml", help="the test (TOML; configs/template.toml shows every key)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override one configuration value (TOML syntax), repeatable")
    p.add_argument("--out", metavar="DIR", default=None, help="folder of the log (default out/<run.name>)")
    p.add_argument("--realtime", action="store_true", help="pace every tick against the wall clock")
    p.add_argument("--hil", metavar="udp://HOST:PORT", default=None,
                   help="run against a HIL target (shorthand of --set rig.kind='udp' --set rig.url=...)")
    p.add_argument("--live", metavar="[HOST:]PORT", nargs="?", const="127.0.0.1:8765", default=None,
                   help="stream the run to Foxglove while it runs (ws://127.0.0.1:8765 without a value; "
                        "docs/foxglove/rtht-rig.json is the layout)")
    p.add_argument("--quiet", action="store_true", help="no progress line")


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``run`` to the ``rig`` command line."""
    p = subparsers.add_parser("run", help="run one hybrid test from a configuration file",
                              description=__doc__.split("\n\n")[0])
    _add_arguments(p)
    p.set_defaults(func=run)
    return p


class _Progress:
    """One line on stderr: a bar on a terminal, else a line per 10 %."""

    def __init__(self, name: str, stream=None):
        self.name, self.stream, self.t0, self.last = name, stream or sys.stderr, time.perf_counter(), -1
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def __call__(self, fraction: float, text: str) -> None:
        pct = int(100 * min(1.0, max(0.0, fraction)))
        el = time.perf_counter() - self.t0
        eta = f", {el / fraction - el:5.1f} s to go" if fraction > 0.02 else ""
        if self.tty:
            bar = "#" * (pct // 4) + "." * (25 - pct // 4)
            self.stream.write(f"\r{self.name} [{bar}] {pct:3d} %  {text}  {el:6.1f} s{eta}   ")
            self.stream.flush()
        elif pct // 10 != self.last // 10:
            self.stream.write(f"{self.name}: {pct:3d} %  {text}  {el:.1f} s{eta}\n")
            self.stream.flush()
        self.last = pct

    def done(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _pct(x) -> str:
    return "–" if x is None else f"{100 * x:.3g} %"


def verdict_lines(res, cfg) -> list[str]:
    """The verdict of a run: how it ended and its metrics (runner.metrics), as text lines."""
    from runner.metrics import outcome
    m = res.metrics
    ended = "completed" if res.stop_reason == "completed" else f"stopped ({res.stop_reason}): {res.message}"
    lines = [f"{cfg.run.name}: {ended}; outcome: {outcome(res.stop_reason, m)}"]
    if not m.get("adaptation_ticks"):
        lines.append("  no adaptation phase was run")
    else:
        y = m.get("y_amp_m")
        tts = m.get("time_to_stability_s")
        viol = m.get("violations")
        lines += [
            f"  time to stability     {'not reached' if tts is None else f'{tts:.4g} s'} "
            f"({viol} tick(s) with P_in < P_lim)",
            f"  final gap             {_pct(m.get('final_gap_rel'))} of y_amp^VIR = {y:.4g} m "
            f"(gap offset {_pct(m.get('final_gap_offset_rel'))})",
            f"  peak gap              {_pct(m.get('peak_gap_rel'))} of y_amp^VIR",
            f"  energy outflow        {m.get('energy_outflow_j'):.4g} J (peak power outflow "
            f"{m.get('peak_power_outflow_w'):.4g} W)",
            f"  final mu              {m.get('final_mu'):.4g} 1/s (mu_init {cfg.adaptation.mu_init:g} 1/s)",
        ]
    if res.log_path:
        lines.append(f"  log                   {res.log_path}  (rig log summary {res.log_path})")
    code = EXIT.get(res.stop_reason, 3)
    meaning = {0: "completed", 1: "stopped before the end, in a safe state", 3: "ended on an error"}[code]
    lines.append(f"exit status {code}: {meaning}")
    return lines


def run(args) -> int:
    """``rig run``: returns the exit status."""
    from controller.identification import IdentificationIncomplete
    from runner.build import preflight
    from runner.loop import log_path_of, run_hybrid_test
    from testconfig import ConfigError, hil_overrides, load_config
    from tickjit import JitError

    try:
        cfg = load_config(args.config, list(args.overrides) + hil_overrides(args.hil))
        p_gu = preflight(cfg)
    except ConfigError as e:
        print(f"{_PROG}: error: {e}", file=sys.stderr)
        return 2
    except JitError as e:
        print(f"{_PROG}: error: {e}", file=sys.stderr)
        return 3
    out = pathlib.Path(args.out) if args.out else pathlib.Path("out") / cfg.run.name
    live = None
    if args.live is not None:
        from runlog.live import LiveView, parse_address
        try:
            live = LiveView(*parse_address(args.live))
        except (ValueError, OSError, RuntimeError) as e:
            print(f"{_PROG}: error: --live: {e}", file=sys.stderr)
            return 2
        print(f"live view: {live.url} (Foxglove: open a WebSocket connection; layout docs/foxglove/rtht-rig.json)",
              file=sys.stderr)
    progress = None if args.quiet else _Progress(cfg.run.name)
    try:
        res = run_hybrid_test(cfg, out, p_gu=p_gu, realtime=args.realtime, progress=progress, live=live)
    except IdentificationIncomplete as e:      # a stall of a real-time link: on record in the log, run it again
        if progress is not None:
            progress.done()
        log = log_path_of(cfg, out)
        print(f"{_PROG}: error: {' '.join(str(e).split())}; the rig is in its safe state"
              + (f", the log {log} says so" if log else "") + "; run the test again", file=sys.stderr)
        return EXIT["error"]
    finally:
        if live is not None:
            live.close()
    if progress is not None:
        progress.done()
    print("\n".join(verdict_lines(res, cfg)))
    return EXIT.get(res.stop_reason, 3)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog=_PROG, description=__doc__.split("\n\n")[0])
    _add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
