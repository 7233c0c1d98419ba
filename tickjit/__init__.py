"""The compiled tick's one decorator: numba's ``njit`` with the project's defaults, and the switch to the reference.

* :func:`njit` compiles with ``cache=True`` (the machine code is kept in
  ``__pycache__``: the first run of a fresh checkout compiles, later ones
  start at once) and without ``fastmath``, so floating point stays IEEE and
  follows the reference's order of operations.
* ``RTHT_NO_JIT=1`` in the environment switches the compiled tick off: the
  runner then runs the readable reference (the component classes), and a
  kernel called anyway runs as plain Python.
* :func:`compiled` runs a first call (the compilation) under a guard: a
  failure of numba is raised as :class:`JitError`, one line saying what
  failed and how to run without it, not a traceback through generated code.

This module imports nothing of the project.
"""
from __future__ import annotations

import hashlib
import os
import pathlib

__all__ = ["njit", "enabled", "JitError", "ENV", "compiled", "key_cache_on"]

#: the environment variable that switches the compiled tick off
ENV = "RTHT_NO_JIT"


class JitError(RuntimeError):
    """numba could not compile or run a kernel of the tick."""


def enabled() -> bool:
    """Whether the compiled tick is on (``RTHT_NO_JIT`` unset, empty or ``0``)."""
    return os.environ.get(ENV, "") in ("", "0")


def njit(func=None, **options):
    """``numba.njit(cache=True, nogil=True, _nrt=False)``, or with ``RTHT_NO_JIT=1`` the plain Python function.

    Kernels allocate nothing (their scratch arrays come with their state), so
    numba's reference counting is switched off: with it on, every array taken
    out of a kernel's named tuple in a branch cost an atomic increment and
    decrement, ten times the arithmetic of a tick. They touch no Python
    object, so they run without the GIL (``nogil``): the live view's
    publisher thread serializes while a block of ticks runs, instead of
    making the loop wait for the GIL between blocks.
    """
    def deco(f):
        if not enabled():
            return f
        try:
            import numba
        except ImportError as e:
            raise JitError(f"numba is not installed ({e}); install the project with pip, or set {ENV}=1 "
                           "to run the readable reference") from None
        return numba.njit(cache=True, nogil=True, _nrt=False, **options)(f)
    return deco(func) if func is not None else deco


def compiled(what: str, call, *args):
    """``call(*args)``, with a numba failure (typing, lowering, a missing library) as one :class:`JitError`."""
    try:
        return call(*args)
    except Exception as e:          # noqa: BLE001 - numba raises many classes; only its own are translated
        mod = type(e).__module__ or ""
        if mod.startswith("numba") or "numba" in type(e).__name__.lower():
            msg = " ".join(str(e).split())
            msg = msg if len(msg) <= 300 else msg[:300] + " ..."
            raise JitError(f"numba could not compile {what}: {type(e).__name__}: {msg} "
                           f"(set {ENV}=1 to run the readable reference instead)") from None
        raise


def key_cache_on(funcs, paths) -> None:
    """Key numba's on-disk cache of ``funcs`` on the contents of ``paths`` too.

    numba keys a cached function on its own source file only: a function that calls compiled
    code in another file keeps running the old machine code after that file changed, as long as
    the argument types stay the same (a controller kind added to controller/kernel.py, a rig step
    changed, would not reach :func:`runner.kernel.run_block`). This folds a hash of ``paths`` into the stamp
    numba compares, so a change in any of them compiles anew. Without numba (``RTHT_NO_JIT=1``),
    or a numba without this internal, it does nothing. A relative path is one from the project's
    root (``"tickjit/views.py"``: a module of ``controller/`` names its callees without ``pathlib``).
    """
    h = hashlib.sha256()
    for p in paths:
        p = pathlib.Path(p)
        if not p.is_absolute():
            p = pathlib.Path(__file__).resolve().parents[1] / p
        h.update(str(p.name).encode())
        h.update(p.read_bytes() if p.is_file() else b"")
    for f in funcs:
        cache_file = getattr(getattr(f, "_cache", None), "_cache_file", None)
        stamp = getattr(cache_file, "_source_stamp", None)
        if stamp is not None:
            cache_file._source_stamp = hashlib.sha256(repr(stamp).encode() + h.digest()).digest()


def _monotonic():
    """A monotonic clock in ns that compiled code can call (clock_gettime, CLOCK_MONOTONIC: perf_counter's)."""
    import time
    if not enabled() or not hasattr(time, "CLOCK_MONOTONIC"):
        def monotonic_ns(ts):
            return time.perf_counter_ns()
        return monotonic_ns
    import numba
    from numba import types
    clock_gettime = types.ExternalFunction("clock_gettime", types.int32(types.int32, types.intp))
    clock_id = int(time.CLOCK_MONOTONIC)

    @numba.njit(cache=True, _nrt=False)
    def monotonic_ns(ts):
        """Now [ns]; ``ts`` is a scratch (2,) int64 array."""
        clock_gettime(clock_id, ts.ctypes.data)
        return ts[0] * 1000000000 + ts[1]
    return monotonic_ns


#: ``monotonic_ns(ts) -> int``: the clock of ``time.perf_counter_ns``, callable from compiled code
monotonic_ns = _monotonic()
__all__ += ["monotonic_ns"]
