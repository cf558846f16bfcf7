"""Atomic operations on int64 array entries for numba kernels (CPU), as LLVM atomics.

numba's CPU target has no atomics; these intrinsics give the few that the substep loop of
:func:`~tet_adaptive_ros.sim.kernels.advance` needs to hand out work and wait for it inside one
parallel region (instead of a fork/join per pass): a fetch-and-add that claims a task or
counts one done or sets a flag (sequentially consistent), an acquire load that sees the writes
made before a counted task, and a spin-wait hint. Each takes a 1-d int64 array and an index;
the entry must stay aligned (numpy's own allocation is) and be touched only through these while
threads share it.
"""

import platform

from llvmlite import ir
from numba.core import cgutils, types
from numba.extending import intrinsic

# x86's PAUSE keeps a spinning hyperthread from starving its sibling (and saves the pipeline
# flush when the awaited store lands); other targets spin without a hint
_X86 = platform.machine().lower() in ("x86_64", "amd64", "i386", "i686")


def _entry_pointer(context, builder, ary_type, ary, index):
    array = context.make_array(ary_type)(context, builder, ary)
    return cgutils.get_item_pointer(context, builder, ary_type, array, [index])


def _int64_vector(ary):
    """Tell whether a numba type is a 1-d int64 array (anything else: no signature, a TypingError at the call)."""
    return isinstance(ary, types.Array) and ary.dtype == types.int64 and ary.ndim == 1


@intrinsic
def fetch_add(typingctx, ary, index, value):
    """Add ``value`` to ``ary[index]`` atomically and return the entry's previous value (int64)."""
    if not _int64_vector(ary):
        return None
    sig = types.int64(ary, index, value)

    def codegen(context, builder, signature, args):
        ptr = _entry_pointer(context, builder, signature.args[0], args[0], args[1])
        val = context.cast(builder, args[2], signature.args[2], types.int64)
        return builder.atomic_rmw("add", ptr, val, "seq_cst")

    return sig, codegen


@intrinsic
def load_acquire(typingctx, ary, index):
    """Read ``ary[index]`` (int64) with acquire order: writes made before its release are visible after."""
    if not _int64_vector(ary):
        return None
    sig = types.int64(ary, index)

    def codegen(context, builder, signature, args):
        ptr = _entry_pointer(context, builder, signature.args[0], args[0], args[1])
        return builder.load_atomic(ptr, "acquire", 8)

    return sig, codegen


@intrinsic
def spin_pause(typingctx):
    """Hint to the CPU that this thread spins on a value another thread will write (x86 PAUSE)."""
    sig = types.void()

    def codegen(context, builder, signature, args):
        if _X86:
            fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), []),
                                                "llvm.x86.sse2.pause")
            builder.call(fn, [])
        return context.get_dummy_value()

    return sig, codegen
