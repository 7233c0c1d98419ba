"""The ``rig`` command line: a small registry of subcommands.

Each entry of :data:`SUBCOMMANDS` names a module that exposes
``register(subparsers)``: it adds its parser and sets ``func`` (a callable
``func(args) -> int``) with ``set_defaults``. Modules are imported only when
needed: ``rig log ...`` imports ``rigcli.log`` alone; ``rig -h`` imports
them all to list them. A module that fails to import does not break the
others: its command then reports the import error.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

if "DISPLAY" not in os.environ:      # headless: MuJoCo picks its OpenGL backend when it is first imported
    os.environ.setdefault("MUJOCO_GL", "egl")

__all__ = ["SUBCOMMANDS", "build_parser", "main"]

# name -> module exposing register(subparsers); one line each
SUBCOMMANDS: dict[str, str] = {
    "run": "rigcli.run",
    "sweep": "rigcli.sweep",
    "log": "rigcli.log",
    "characterize": "rigcli.characterize",
    "excite": "rigcli.excite",
    "calibrate": "rigcli.calibrate",
    "serve": "rigcli.serve",
    "conformance": "rigcli.conformance",
    "render": "rigcli.render",
}


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("rtht-rig")
    except PackageNotFoundError:
        return "unknown"


def _register(subparsers, name: str, module: str) -> None:
    try:
        mod = importlib.import_module(module)
        mod.register(subparsers)
    except Exception as e:  # keep the other commands usable
        msg = f"{type(e).__name__}: {e}"
        p = subparsers.add_parser(name, help=f"(unavailable: {msg})", add_help=False)
        p.add_argument("rest", nargs=argparse.REMAINDER)

        def unavailable(args, _name=name, _msg=msg) -> int:
            print(f"rig {_name}: error: this command is unavailable ({_msg})", file=sys.stderr)
            return 1

        p.set_defaults(func=unavailable)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The ``rig`` parser with every subcommand, or only ``only``."""
    ap = argparse.ArgumentParser(prog="rig", description="Open virtual test rig for real-time hybrid testing.")
    ap.add_argument("--version", action="version", version=f"rig (rtht-rig) {_version()}")
    sub = ap.add_subparsers(dest="command", metavar="{" + ",".join(SUBCOMMANDS) + "}")
    for name, module in SUBCOMMANDS.items():
        if only is None or name == only:
            _register(sub, name, module)
    return ap


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    first = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(first if first in SUBCOMMANDS else None)
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(func(args) or 0)
    except KeyboardInterrupt:
        print("rig: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `rig log export LOG -o - | head`
        try:
            sys.stdout = None  # type: ignore[assignment]
        except Exception:
            pass
        return 0


if __name__ == "__main__":
    sys.exit(main())
