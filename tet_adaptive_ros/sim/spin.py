"""Atomic integers and a spinning barrier for numba threads that stay in one parallel region.

Numba's CPU target has no atomics or barriers, and every ``prange`` loop is a fork/join of the
thread pool (about 4 us with the OpenMP layer on two cores). A substep of a mid-sized
multi-rate front costs 10-50 us on two threads, so two fork/joins a substep were a sizeable part
of it. :func:`~tet_adaptive_ros.sim.kernels.advance` therefore runs all its substeps inside one
``prange`` over the threads, and the threads meet at a :func:`barrier` (a few hundred ns)
between the force pass and the vertex pass.

The operations are LLVM atomics on the entries of a small int64 array (``sync``), emitted with
numba's ``@intrinsic``: sequentially consistent read-modify-writes, acquire loads and release
stores, so every plain store a thread made before a barrier is seen by the others after it.

``sync`` layout (:data:`SYNC_SIZE` int64 entries, zeroed by the caller before the region):
``[0]`` threads arrived at the current barrier, ``[1]`` barrier generation, ``[2]`` threads
that entered the region, ``[3]`` the region's mode (0 undecided, 1 one thread does all the work,
2 all threads take part), ``[4:8]`` what the region hands back (:data:`RESULT`), the rest padding.

The caller reads ``sync`` after the region with these atomics too: LLVM has been seen to
forward the zeros stored before a ``prange`` loop to a plain load after it, as if the loop's
threads had not written the array (numba 0.68).
"""

import platform

from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

SYNC_SIZE = 16  # two cache lines of int64: the counters do not share a line with other data
_ARRIVED, _GENERATION, _ENTERED, _MODE = 0, 1, 2, 3
MODE = _MODE
RESULT = 4  # first of the entries free for the region's results
MODE_UNDECIDED, MODE_SERIAL, MODE_PARALLEL = 0, 1, 2
#: spins that the first thread waits for the others to enter the region before it does all the
#: work alone (they never come when numba runs the region's iterations on fewer threads)
ENTER_SPINS = 1 << 22

_X86 = platform.machine().lower() in ("x86_64", "amd64", "i386", "i686")


def _pointer(context, builder, arrty, arr, idx):
    ary = context.make_array(arrty)(context, builder, arr)
    return cgutils.get_item_pointer(context, builder, arrty, ary, [idx], wraparound=False)


@intrinsic
def atomic_add(typingctx, arr, idx, value):
    """Add ``value`` to ``arr[idx]`` (int64 1-d) atomically; return the old value."""
    sig = types.int64(arr, idx, value)

    def codegen(context, builder, sig, args):
        ptr = _pointer(context, builder, sig.args[0], args[0], args[1])
        val = context.cast(builder, args[2], sig.args[2], types.int64)
        return builder.atomic_rmw("add", ptr, val, "seq_cst")

    return sig, codegen


@intrinsic
def atomic_load(typingctx, arr, idx):
    """Return ``arr[idx]`` (int64 1-d), an acquire load."""
    sig = types.int64(arr, idx)

    def codegen(context, builder, sig, args):
        ptr = _pointer(context, builder, sig.args[0], args[0], args[1])
        return builder.load_atomic(ptr, "acquire", 8)

    return sig, codegen


@intrinsic
def atomic_store(typingctx, arr, idx, value):
    """Set ``arr[idx]`` (int64 1-d) to ``value``, a release store."""
    sig = types.void(arr, idx, value)

    def codegen(context, builder, sig, args):
        ptr = _pointer(context, builder, sig.args[0], args[0], args[1])
        val = context.cast(builder, args[2], sig.args[2], types.int64)
        builder.store_atomic(val, ptr, "release", 8)
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def atomic_store_float(typingctx, arr, idx, value):
    """Store the float64 ``value`` bit for bit into ``arr[idx]`` (int64 1-d), a release store."""
    sig = types.void(arr, idx, value)

    def codegen(context, builder, sig, args):
        ptr = _pointer(context, builder, sig.args[0], args[0], args[1])
        val = context.cast(builder, args[2], sig.args[2], types.float64)
        builder.store_atomic(builder.bitcast(val, ir.IntType(64)), ptr, "release", 8)
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def atomic_load_float(typingctx, arr, idx):
    """Return the float64 stored bit for bit in ``arr[idx]`` (int64 1-d), an acquire load."""
    sig = types.float64(arr, idx)

    def codegen(context, builder, sig, args):
        ptr = _pointer(context, builder, sig.args[0], args[0], args[1])
        return builder.bitcast(builder.load_atomic(ptr, "acquire", 8), ir.DoubleType())

    return sig, codegen


@intrinsic
def atomic_cas(typingctx, arr, idx, expected, value):
    """Set ``arr[idx]`` (int64 1-d) to ``value`` if it holds ``expected``; return the value it held."""
    sig = types.int64(arr, idx, expected, value)

    def codegen(context, builder, sig, args):
        ptr = _pointer(context, builder, sig.args[0], args[0], args[1])
        exp = context.cast(builder, args[2], sig.args[2], types.int64)
        val = context.cast(builder, args[3], sig.args[3], types.int64)
        pair = builder.cmpxchg(ptr, exp, val, "seq_cst", "seq_cst")
        return builder.extract_value(pair, 0)

    return sig, codegen


@intrinsic
def cpu_relax(typingctx):
    """Hint the core that this is a spin-wait loop (x86 ``pause``; nothing elsewhere)."""
    sig = types.void()

    def codegen(context, builder, sig, args):
        if _X86:
            fnty = ir.FunctionType(ir.VoidType(), [])
            fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.x86.sse2.pause")
            builder.call(fn, [])
        return context.get_dummy_value()

    return sig, codegen


@njit(nogil=True, cache=True, inline="always")
def reset(sync):
    """Zero ``sync`` (atomic stores, so that they stay before the region that reads them)."""
    for k in range(sync.shape[0]):
        atomic_store(sync, k, 0)


@njit(nogil=True, cache=True)
def enter(sync, tid, threads):
    """Decide, once per region, whether all ``threads`` threads run it; return True when they do.

    Every thread calls it first. The last to enter switches the region to parallel; thread 0
    switches it to serial if the others have not all entered within :data:`ENTER_SPINS` spins
    (they run one after another when numba gives the region fewer threads than iterations, and
    a barrier would then wait forever). The losing switch fails atomically, so all threads see
    one mode. In serial mode thread 0 does all the work and the others return at once.
    """
    if atomic_add(sync, _ENTERED, 1) == threads - 1:
        atomic_cas(sync, _MODE, MODE_UNDECIDED, MODE_PARALLEL)
    spins = 0
    while True:
        mode = atomic_load(sync, _MODE)
        if mode != MODE_UNDECIDED:
            return mode == MODE_PARALLEL
        if tid == 0:
            spins += 1
            if spins >= ENTER_SPINS:
                old = atomic_cas(sync, _MODE, MODE_UNDECIDED, MODE_SERIAL)
                return old == MODE_PARALLEL
        cpu_relax()


@njit(nogil=True, cache=True, inline="always")
def barrier(sync, threads):
    """Wait until all ``threads`` threads of the region have called it (a central, generation-counted barrier)."""
    gen = atomic_load(sync, _GENERATION)
    if atomic_add(sync, _ARRIVED, 1) == threads - 1:
        atomic_store(sync, _ARRIVED, 0)
        atomic_add(sync, _GENERATION, 1)
        return
    while atomic_load(sync, _GENERATION) == gen:
        cpu_relax()
