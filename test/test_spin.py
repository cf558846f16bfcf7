"""The spinning barrier and atomics the substep loop's threads meet at (sim.spin).

Every round each thread writes its slot and, after a barrier, checks all the others' slots of
that round: a barrier that let a thread through early, or a store not seen after it, shows as
a wrong sum. The fallback is tested where numba runs the region's iterations one after another.
"""

import numba
import numpy as np
import pytest
from numba import njit, prange

from tet_adaptive_ros.sim import spin


@njit(nogil=True)
def _rounds(tid, threads, sync, slots, n_rounds, errors):
    if not spin.enter(sync, tid, threads):
        if tid == 0:  # serial: this thread plays every part
            for r in range(n_rounds):
                for k in range(threads):
                    slots[k] = r * 1000 + k
        return
    for r in range(n_rounds):
        slots[tid] = r * 1000 + tid
        spin.barrier(sync, threads)
        total = 0
        for k in range(threads):
            total += slots[k]
        if total != threads * r * 1000 + threads * (threads - 1) // 2:
            errors[tid] += 1
        spin.barrier(sync, threads)  # nobody writes round r + 1 before all have read round r


@njit(parallel=True, nogil=True)
def _region(threads, n_rounds):
    sync = np.empty(spin.SYNC_SIZE, dtype=np.int64)
    spin.reset(sync)
    slots = np.zeros(threads, dtype=np.int64)
    errors = np.zeros(threads, dtype=np.int64)
    for tid in prange(threads):
        _rounds(np.int64(tid), threads, sync, slots, n_rounds, errors)
    return spin.atomic_load(sync, spin.MODE), spin.atomic_load(sync, 1), errors, slots


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs two numba threads")
def test_barrier_orders_every_round_on_two_threads():
    before = numba.get_num_threads()
    numba.set_num_threads(2)
    try:
        mode, generation, errors, slots = _region(2, 20000)
    finally:
        numba.set_num_threads(before)
    assert mode == spin.MODE_PARALLEL
    assert generation == 2 * 20000  # two barriers a round, each passed once by both
    assert errors.tolist() == [0, 0]
    assert slots.tolist() == [19999000, 19999001]


def test_region_falls_back_to_one_thread_when_numba_runs_it_serially():
    before = numba.get_num_threads()
    numba.set_num_threads(1)  # two iterations on one thread: a barrier would wait forever
    try:
        mode, generation, errors, slots = _region(2, 50)
    finally:
        numba.set_num_threads(before)
    assert mode == spin.MODE_SERIAL
    assert generation == 0 and errors.tolist() == [0, 0]
    assert slots.tolist() == [49000, 49001]


@njit
def _atomics():
    a = np.empty(spin.SYNC_SIZE, dtype=np.int64)
    spin.reset(a)
    old = spin.atomic_add(a, 3, 5)
    seen = spin.atomic_cas(a, 3, 4, 9)   # fails: holds 5
    won = spin.atomic_cas(a, 3, 5, 7)    # succeeds
    spin.atomic_store_float(a, 4, -1.25e-3)
    return old, seen, won, spin.atomic_load(a, 3), spin.atomic_load_float(a, 4), a.sum() - 7 - a[4]


def test_atomic_operations_return_what_they_say():
    old, seen, won, now, value, rest = _atomics()
    assert (old, seen, won, now) == (0, 5, 5, 7)
    assert value == -1.25e-3
    assert rest == 0
