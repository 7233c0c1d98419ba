"""``rig conformance``: check a live HIL target against docs/hil-protocol.md, rule by rule.

Usage::

    rig conformance udp://HOST:PORT [--ramp-max-s 1] [--extrapolate-s 0.005] [--timeout-s 2]
                    [--only ID[,ID...]] [--list] [--json] [--quiet]

Plays the host with raw packets through every state and rule of the
protocol (:mod:`rig.hil.conformance`), one session per check, and prints a
table: one row per check with the rules and the section it tests, pass or
FAIL, and what it saw. Progress goes to stderr. Exit status: 0 if every
check passed, 1 if one failed, 2 for bad arguments.

The check drives the rig (it enables it, moves it within its limits and
e-stops it): run it with the rig in a safe configuration.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys

__all__ = ["register", "run", "main"]

_PROG = "rig conformance"
_DESCRIPTION = ("Check a live HIL target against docs/hil-protocol.md: every rule, one row per check, "
                "exit status 0 only if all pass. It enables, moves and e-stops the rig: run it with the rig "
                "in a safe configuration.")


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("url", nargs="?", help="the target, udp://HOST:PORT")
    p.add_argument("--ramp-max-s", type=float, default=1.0, metavar="S",
                   help="the target's longest ramp (R26, not on the wire; default 1, rig serve's target.ramp_max_s)")
    p.add_argument("--extrapolate-s", type=float, default=0.005, metavar="S",
                   help="the target's projection horizon (R4, not on the wire; default 0.005, rig serve's "
                        "target.extrapolate_s; 0: it never projects)")
    p.add_argument("--timeout-s", type=float, default=2.0, metavar="S",
                   help="how long to wait for an answer that must come (default 2)")
    p.add_argument("--only", metavar="ID[,ID...]", default="", help="run only these checks (see --list)")
    p.add_argument("--list", action="store_true", help="list the checks and the rules they test, then exit")
    p.add_argument("--json", action="store_true", help="print the rows as one JSON object instead of the table")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``conformance`` to the ``rig`` command line."""
    p = subparsers.add_parser("conformance", help="check a live HIL target against the protocol, rule by rule",
                              description=_DESCRIPTION)
    _add_arguments(p)
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    """``rig conformance``: run the checks, print the table; 0 if all passed, 1 if not, 2 for bad arguments."""
    from rig.hil import conformance as C

    if args.list:
        for c in C.CHECKS:
            print(f"{c.id:<21} {c.rules:<9} {c.section:<9} {c.title}")
        return 0
    if not args.url:
        print(f"{_PROG}: error: the target's URL is required (udp://HOST:PORT)", file=sys.stderr)
        return 2
    try:
        opt = C.Options(ramp_max_s=args.ramp_max_s, extrapolate_s=args.extrapolate_s, timeout_s=args.timeout_s)
        only = [x.strip() for x in args.only.split(",") if x.strip()]
        unknown = [x for x in only if x not in C.check_ids()]
        if unknown:
            raise ValueError(f"--only: unknown check '{unknown[0]}' (see --list)")
        from rig.hil.udp import parse_url
        parse_url(args.url)
    except ValueError as e:
        print(f"{_PROG}: error: {e}", file=sys.stderr)
        return 2

    def progress(row):
        if not args.quiet:
            print(f"[{_PROG}] {row.id}: {'pass' if row.passed else 'FAIL'} ({row.seconds:.2f} s)",
                  file=sys.stderr, flush=True)

    try:
        rows = C.run(args.url, opt, only=only or None, progress=progress)
    except (ValueError, OSError) as e:
        print(f"{_PROG}: error: {e}", file=sys.stderr)
        return 2
    if args.json:
        import json
        print(json.dumps({"target": args.url, "passed": all(r.passed for r in rows),
                          "rows": [dataclasses.asdict(r) for r in rows]}, indent=1))
    else:
        print(f"rig conformance {args.url}")
        print(C.format_table(rows))
    return 0 if rows and all(r.passed for r in rows) else 1


def main(argv: list[str] | None = None) -> int:
    """``python -m rigcli.conformance URL [options]``: the same as ``rig conformance URL [options]``."""
    p = argparse.ArgumentParser(prog=_PROG, description=_DESCRIPTION)
    _add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
