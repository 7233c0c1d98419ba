"""``rig serve``: run the simulated rig as a HIL target behind the UDP protocol.

Usage::

    rig serve [--config FILE] [--set KEY=VALUE ...] [--host 127.0.0.1] [--port 0]
              [--once] [--max-seconds S] [--seed N] [--quiet]

The rig is the configuration's ``[rig]`` (``rig.kind = "sim"``) at ``run.dt``;
every setting of the target is a ``[target]`` key, e.g.
``--set target.watchdog_s=0.02``, ``--set target.demand_rate_m_s=1``,
``--set target.faults.drop=0.05`` or ``--set 'target.faults.outages=[[0.3, 0.02]]'``
(faults for tests). It prints ``listening udp://HOST:PORT`` on stdout (flushed)
when ready; a diagnostic log goes to stderr (:mod:`rig.hil.target.serve`).
"""
from __future__ import annotations

import argparse
import signal
import sys

__all__ = ["register", "run", "main"]

_PROG = "rig serve"
_DESCRIPTION = ("Run the simulated rig of a test configuration as a HIL target behind the UDP protocol "
                "(docs/hil-protocol.md). Every setting of the target is a [target] key: "
                "--set target.watchdog_s=0.02, --set target.faults.drop=0.05, "
                "--set 'target.faults.outages=[[0.3, 0.02]]'.")


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="test configuration (TOML): its [run], [rig] and [target] tables")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override one configuration value (TOML syntax), repeatable; e.g. run.dt=0.001, "
                        "target.watchdog_s=0.05, target.faults.drop=0.05")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=0, help="UDP port (default 0: pick a free one and print it)")
    p.add_argument("--once", action="store_true", help="exit after one session")
    p.add_argument("--max-seconds", type=float, default=0.0, metavar="S",
                   help="stop serving after this long (default 0: no limit)")
    p.add_argument("--seed", type=int, default=None, help="seed of the rig (default: run.seed)")
    p.add_argument("--quiet", action="store_true", help="no diagnostic log on stderr")
    p.add_argument("--stepped", action="store_true",
                   help="stepped timing (docs/hil-protocol.md R35): while enabled, take each sample once the "
                        "host has answered the last one; the same as --set target.timing=\"stepped\"")


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``serve`` to the ``rig`` command line."""
    p = subparsers.add_parser("serve", help="run the simulated rig as a HIL target behind the UDP protocol",
                              description=_DESCRIPTION)
    _add_arguments(p)
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    """``rig serve``: serve until done; return the exit status (2: a bad configuration or no socket)."""
    from rig.hil.target.serve import build_emulator
    from testconfig import load_config

    try:
        cfg = load_config(args.config, [*args.overrides, *(['target.timing="stepped"'] if args.stepped else [])])
        emu = build_emulator(cfg, host=args.host, port=args.port, once=args.once, max_seconds=args.max_seconds,
                             seed=args.seed, quiet=args.quiet)
    except Exception as e:      # noqa: BLE001 - one line, no traceback
        print(f"{_PROG}: error: {e}", file=sys.stderr)
        return 2
    try:
        host, port = emu.open()
    except Exception as e:      # noqa: BLE001
        print(f"{_PROG}: error: {type(e).__name__}: {e}", file=sys.stderr)
        emu.close()
        return 2

    def _stop(signum, frame):
        emu.stop_requested = True

    old = {sig: signal.signal(sig, _stop) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        emu.log_line(f"rig {emu.name}, dt = {emu.dt * 1e3:g} ms, n_iface = {emu.n}, "
                     f"limits {emu.limits.describe()}" + (f", faults {emu.faults}" if emu.faults.active else ""))
        print(f"listening udp://{host}:{port}", flush=True)
        return emu.serve()
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
        emu.close()


def main(argv: list[str] | None = None) -> int:
    """``python -m rigcli.serve [options]``: the same as ``rig serve [options]``."""
    p = argparse.ArgumentParser(prog=_PROG, description=_DESCRIPTION)
    _add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
