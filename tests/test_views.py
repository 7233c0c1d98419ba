"""tickjit.views: a kernel's arrays handed to compiled code as one table of addresses."""
from __future__ import annotations

import pathlib
from typing import NamedTuple

import numpy as np
import pytest

from tickjit import enabled, njit
from tickjit.views import B2, F1, F2, F3, I1, fields_of, table_of, unpacker


class Demo(NamedTuple):
    a: F1
    b: I1
    c: F2
    d: F3
    e: B2
    empty: F1


demo_of = unpacker(Demo)


@njit
def _touch(table, x):
    """Reads every field through the rebuilt kernel and writes one element of each."""
    k = demo_of(table)
    total = 0.0
    for v in k.a:
        total += v
    for v in k.b:
        total += v
    for r in range(k.c.shape[0]):
        for q in range(k.c.shape[1]):
            total += k.c[r, q] * (r + 1) * (q + 2)
    total += k.d[1, 2, 3] + k.d.shape[0] + 10 * k.d.shape[1] + 100 * k.d.shape[2]
    total += k.e.sum() + k.empty.shape[0]
    k.a[-1] = x
    k.b[0] = 7
    k.c[2, 1] = -x
    k.d[0, 1, 2] = 2 * x
    k.e[1, 0] = True
    return total


def _demo():
    rng = np.random.default_rng(1)
    return Demo(a=rng.normal(size=5), b=np.arange(3, dtype=np.int64), c=rng.normal(size=(3, 4)),
                d=rng.normal(size=(2, 3, 4)), e=np.zeros((2, 3), dtype=bool), empty=np.zeros(0))


def test_the_rebuilt_kernel_reads_and_writes_the_arrays_themselves():
    k = _demo()
    k.e[0, 2] = True
    expect = (k.a.sum() + k.b.sum() + sum(k.c[r, q] * (r + 1) * (q + 2) for r in range(3) for q in range(4))
              + k.d[1, 2, 3] + 2 + 30 + 400 + 1 + 0)
    got = _touch(table_of(k), 1.5)
    assert got == pytest.approx(expect, rel=1e-15)
    assert k.a[-1] == 1.5 and k.b[0] == 7 and k.c[2, 1] == -1.5 and k.d[0, 1, 2] == 3.0 and k.e[1, 0]
    assert k.e.sum() == 2                       # nothing else of the bool array was written


@pytest.mark.skipif(not enabled(), reason="the table is the kernel itself without numba")
def test_the_table_holds_each_fields_address_and_shape():
    k = _demo()
    t = table_of(k)
    assert t.dtype == np.int64 and t.shape == (6 * 4,)
    assert t[0] == k.a.ctypes.data and list(t[1:4]) == [5, 0, 0]
    assert t[12] == k.d.ctypes.data and list(t[13:16]) == [2, 3, 4]


@pytest.mark.skipif(not enabled(), reason="the table is the kernel itself without numba")
@pytest.mark.parametrize("field, value, words", [
    ("a", np.zeros(5, dtype=np.float32), "Demo.a: compiled code takes a float64 1-D array, got float32 1-D"),
    ("b", np.zeros((3, 1), dtype=np.int64), "Demo.b: compiled code takes a int64 1-D array, got int64 2-D"),
    ("c", np.zeros((4, 3)).T, "Demo.c: compiled code takes a C-contiguous array"),
    ("a", np.zeros(10)[::2], "Demo.a: compiled code takes a C-contiguous array"),
    ("e", [[True]], "Demo.e: compiled code takes a bool 2-D array, got list"),
])
def test_an_array_compiled_code_would_misread_is_refused_by_name(field, value, words):
    with pytest.raises(TypeError, match=words.replace("(", r"\(")):
        table_of(_demo()._replace(**{field: value}))


def test_a_field_without_its_annotation_is_refused_by_name():
    class Bare(NamedTuple):
        a: F1
        b: np.ndarray
    with pytest.raises(TypeError, match=r"Bare\.b: annotate it"):
        fields_of(Bare)


def test_the_owners_make_a_new_table_with_every_new_kernel():
    """The controller's and the simulated rig's tables follow their kernels (a stale table is a crash)."""
    from runner.build import build_controller, make_rig
    from testconfig import load_config
    cfg = load_config(pathlib.Path(__file__).resolve().parents[1] / "configs" / "validation.toml")
    ctrl = build_controller(cfg)
    if not hasattr(ctrl, "kernel_table"):
        pytest.skip("the reference controller has no kernel")
    before = ctrl.kernel_table
    ctrl.start_identification(1e-3, 0.1, 0.2)
    assert ctrl.kernel_table is not before
    if enabled():
        assert ctrl.kernel_table[0] == ctrl.kernel.f.ctypes.data
    rig = make_rig(cfg)
    rig.configure()
    k0 = rig.kernel
    rig.kernel = k0._replace(line_f=np.zeros(3))
    t = rig.kernel_table
    if enabled():
        j = k0._fields.index("line_f") * 4
        assert t[j] == rig.kernel.line_f.ctypes.data and t[j + 1] == 3
    else:
        assert t is rig.kernel
    rig.close()


def test_a_copied_controller_ticks_on_its_own_arrays():
    """A copy (or a pickle) gets a table of its own arrays, not the original's addresses."""
    import copy
    from runner.build import build_controller
    from testconfig import load_config
    cfg = load_config(pathlib.Path(__file__).resolve().parents[1] / "configs" / "validation.toml")
    a = build_controller(cfg)
    a.start_identification(1e-3, 0.1, 0.2)
    b = copy.deepcopy(a)
    if enabled() and hasattr(a, "kernel_table"):
        assert b.kernel_table[0] == b.kernel.f.ctypes.data != a.kernel_table[0]
    y, f = np.zeros(1), np.zeros(1)
    for _ in range(50):
        a.step(y, f)
    assert a.k == 50 and b.k == 0             # b's state did not move with a's
    for _ in range(50):
        b.step(y, f)
    assert np.array_equal(a.u, b.u) and b.k == 50
