"""A kernel's arrays handed to compiled code as one table of addresses, not one argument per array.

numba unboxes every array of a named tuple argument at every call: for the
controller's kernel (45 arrays) that is 4.5-6 us a call on this machine,
more than the tick's arithmetic, paid once per tick wherever Python calls
the tick (the HIL host, the paced loop's one tick per deadline, the
simulated rig behind ``rig serve``). :func:`table_of` writes a kernel's
arrays down as one int64 array (per field: address, then its shape), and
the compiled function :func:`unpacker` makes of the kernel's class rebuilds
the named tuple from it as views on the same memory (no copy, nothing
allocated, no reference counting), for 0.3 us a call.

The fields of such a kernel are annotated with what compiled code gets of
them (:data:`F1`, :data:`F2`, :data:`F3`, :data:`I1`, :data:`B2`: dtype and
number of dimensions); :func:`table_of` checks each array against its
annotation (and that it is C-contiguous: a view of another layout would read
the wrong elements) and raises a ``TypeError`` naming the field.

The table holds bare addresses: it is only valid while the kernel it was made
from is alive and its arrays are the same objects. Its owner keeps both and
makes a new table whenever it replaces the kernel (the controller and the
simulated rig: :class:`KernelOwner`). With ``RTHT_NO_JIT=1`` the table is
the kernel itself and the unpacker the identity.
"""
from __future__ import annotations

import typing

import numpy as np

from tickjit import enabled

__all__ = ["F1", "F2", "F3", "I1", "B2", "fields_of", "table_of", "unpacker", "SLOT", "KernelOwner"]

F1 = typing.Annotated[np.ndarray, "float64", 1]
F2 = typing.Annotated[np.ndarray, "float64", 2]
F3 = typing.Annotated[np.ndarray, "float64", 3]
I1 = typing.Annotated[np.ndarray, "int64", 1]
B2 = typing.Annotated[np.ndarray, "bool", 2]

#: int64 entries per field in a table: the address, then up to three dimensions
SLOT = 4
_MAX_NDIM = SLOT - 1


def fields_of(cls) -> tuple[tuple[str, np.dtype, int], ...]:
    """``(name, dtype, ndim)`` of every field of the kernel class ``cls``, from its annotations."""
    hints = typing.get_type_hints(cls, include_extras=True)
    out = []
    for name in cls._fields:
        meta = getattr(hints.get(name), "__metadata__", None)
        if not meta or len(meta) != 2 or not 1 <= meta[1] <= _MAX_NDIM:
            raise TypeError(f"{cls.__name__}.{name}: annotate it with tickjit.views' F1, F2, F3, I1 or B2")
        out.append((name, np.dtype(meta[0]), int(meta[1])))
    return tuple(out)


def table_of(kernel) -> np.ndarray:
    """The (n_fields * SLOT,) int64 table of ``kernel``'s arrays (with ``RTHT_NO_JIT=1``: ``kernel`` itself).

    Raises
    ------
    TypeError
        a field's array is not of its annotated dtype and dimensions, or not C-contiguous.
    """
    if not enabled():
        return kernel
    cls = type(kernel)
    spec = _SPECS.get(cls)
    if spec is None:
        spec = _SPECS[cls] = fields_of(cls)
    t = np.zeros(len(spec) * SLOT, dtype=np.int64)
    for j, (name, dtype, ndim) in enumerate(spec):
        a = getattr(kernel, name)
        if not isinstance(a, np.ndarray) or a.dtype != dtype or a.ndim != ndim:
            got = f"{a.dtype} {a.ndim}-D" if isinstance(a, np.ndarray) else type(a).__name__
            raise TypeError(f"{cls.__name__}.{name}: compiled code takes a {dtype} {ndim}-D array, got {got}")
        if not a.flags.c_contiguous:
            raise TypeError(f"{cls.__name__}.{name}: compiled code takes a C-contiguous array "
                            f"(shape {a.shape}, strides {a.strides})")
        t[j * SLOT] = a.ctypes.data
        t[j * SLOT + 1: j * SLOT + 1 + ndim] = a.shape
    return t


_SPECS: dict = {}


class KernelOwner:
    """What holds a kernel for compiled code: :attr:`kernel`, and its :attr:`kernel_table` made with it.

    Set the kernel only whole (``self.kernel = ...``): every new kernel gets its table. A copy or a
    pickle takes the kernel and never its table (addresses in this process's memory); the copy makes
    a table of its own arrays.
    """

    @property
    def kernel(self):
        """The kernel (a named tuple of arrays annotated for :func:`table_of`)."""
        return self._kernel

    @kernel.setter
    def kernel(self, k) -> None:
        self._kernel = k
        self.kernel_table = table_of(k)       # valid while k is

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state.pop("kernel_table", None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.kernel = self._kernel


def unpacker(cls):
    """A compiled ``f(table) -> cls`` rebuilding a kernel of class ``cls`` from :func:`table_of`'s table.

    Called from compiled code only (an intrinsic); with ``RTHT_NO_JIT=1`` the identity.
    """
    spec = fields_of(cls)
    if not enabled():
        return lambda table: table
    from numba import from_dtype, types
    from numba.core import cgutils
    from numba.extending import intrinsic
    from numba.np.arrayobj import make_array, populate_array

    tys = [types.Array(from_dtype(dtype), ndim, "C") for _, dtype, ndim in spec]
    nt = types.BaseTuple.from_types(tys, cls)
    table_ty = types.Array(types.int64, 1, "C")

    @intrinsic
    def unpack(typingctx, table):
        if table != table_ty:
            return None

        def codegen(context, builder, sig, args):
            base = make_array(table_ty)(context, builder, value=args[0]).data

            def entry(k):
                return builder.load(cgutils.gep_inbounds(builder, base, k))
            values = []
            for j, aryty in enumerate(tys):
                ary = make_array(aryty)(context, builder)
                dty = context.get_data_type(aryty.dtype)
                itemsize = context.get_constant(types.intp, context.get_abi_sizeof(dty))
                shape = [entry(j * SLOT + 1 + d) for d in range(aryty.ndim)]
                strides, acc = [], itemsize
                for d in reversed(range(aryty.ndim)):
                    strides.insert(0, acc)
                    acc = builder.mul(acc, shape[d])
                data = builder.inttoptr(entry(j * SLOT), dty.as_pointer())
                populate_array(ary, data=data, shape=shape, strides=strides, itemsize=itemsize, meminfo=None)
                values.append(ary._getvalue())
            return context.make_tuple(builder, nt, values)
        return nt(table_ty), codegen
    return unpack
