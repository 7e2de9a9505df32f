"""Borrowed array views for the compiled kernels' hot loops (no reference counting).

numba counts references to every array an (inlined) helper receives: two atomic operations
per array per call, some 10 ns each here. A step of the rollout calls helpers with a dozen
arrays, so the counting cost more than the arithmetic. ``borrowed(a)`` is a view of ``a``
with no owner (its meminfo is NULL): passing it costs nothing, and reading or writing it is
reading or writing ``a``, the same bits. The caller keeps ``a`` alive while its views are in
use (an argument of the kernel is kept alive by its caller; an array the kernel allocates is
held by ``keep_alive`` after its last borrowed use). A borrowed view never leaves the kernel.
"""
from __future__ import annotations

from numba import types
from numba.extending import intrinsic
from numba.np.arrayobj import make_array, populate_array

from . import numba_cache  # noqa: F401  (first: where the compiled kernels are cached)


@intrinsic
def borrowed(typingctx, arr):
    """A view of ``arr`` (same data, shape, strides and type) without an owner."""
    if not isinstance(arr, types.Array):
        return None

    def codegen(context, builder, sig, args):
        src = make_array(sig.args[0])(context, builder, value=args[0])
        out = make_array(sig.return_type)(context, builder)
        populate_array(out, data=src.data, shape=src.shape, strides=src.strides,
                       itemsize=src.itemsize, meminfo=None)
        return out._getvalue()
    return arr(arr), codegen


@intrinsic
def keep_alive(typingctx, arrays):
    """A use of ``arrays`` (a tuple) that does nothing: they stay alive up to this point."""
    def codegen(context, builder, sig, args):
        return context.get_dummy_value()
    return types.none(arrays), codegen
