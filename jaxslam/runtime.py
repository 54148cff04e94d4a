"""Process-level settings that the filter's speed depends on.

A filter step at the note's settings allocates some 50 MB of XLA temporaries (the ``S x H x W``
buffer of eq. 3's sums among them) and frees them when it returns. glibc's ``malloc`` serves
allocations that large with ``mmap`` and hands them back to the kernel on ``free``, so every
step page-faults the same 50 MB in again: on the 2-core machine that is 10-11 ms of a 27 ms
step (``python benchmarks/filter_step.py`` with and without this setting,
``--no-retain-memory``). :func:`retain_freed_memory` tells ``malloc`` to serve them from its
heap and keep freed memory for reuse instead.

XLA allocates from its worker threads, and glibc gives those threads their own arenas, each a
chain of 64 MiB heaps. An arena's secondary heap is deleted (unmapped) as soon as it is empty
unless ``M_TOP_PAD`` is at least a heap's size (glibc's ``heap_trim``; the trim threshold does
not enter that test), so a mission's step, whose temporaries overflow a thread's first heap,
mapped a fresh heap and faulted some 42 MB into it on every step (10,830 minor faults per
step, paper-office). With ``M_TOP_PAD`` at 64 MiB the heaps stay and a step faults nothing.

The cost is that the process keeps its peak heap (for a mission a few hundred MB) rather than
returning freed memory to the system. The setting is process-wide; :func:`make_filter
<jaxslam.filter.make_filter>` and the ``jaxslam`` command line apply it unless the environment
variable ``JAXSLAM_RETAIN_MEMORY=0`` is set. Outside glibc (macOS, musl) it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

__all__ = ["as_raw_key", "retain_freed_memory"]

# mallopt(3) parameters (glibc <malloc.h>).
_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3
_MMAP_THRESHOLD = 1 << 30  # serve allocations below 1 GiB from the heap
_TRIM_THRESHOLD = (1 << 31) - 1  # never trim the heap's top back to the kernel
# Keep a thread arena's emptied heaps: glibc deletes a secondary heap of a thread's arena
# (64 MiB each) as soon as it is empty unless M_TOP_PAD covers a whole heap; the trim
# threshold does not apply to that test.
_TOP_PAD = 64 << 20

_applied: bool | None = None


def retain_freed_memory(force: bool = False) -> bool:
    """Let glibc ``malloc`` keep large freed blocks for reuse (see the module docstring).

    Idempotent; the first call decides. ``JAXSLAM_RETAIN_MEMORY=0`` in the environment turns
    it off (unless ``force``).

    Returns:
        Whether the setting is in effect in this process.
    """
    global _applied
    if _applied is not None and not force:
        return _applied
    if not force and os.environ.get("JAXSLAM_RETAIN_MEMORY", "1").strip() == "0":
        _applied = False
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        libc = None
    # glibc only: the mallopt parameters below are glibc's.
    if libc is None or not hasattr(libc, "gnu_get_libc_version") or not hasattr(libc, "mallopt"):
        _applied = False
        return False
    mallopt = libc.mallopt
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    ok = mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD) == 1
    ok = (mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD) == 1) and ok
    ok = (mallopt(_M_TOP_PAD, _TOP_PAD) == 1) and ok
    _applied = ok
    return ok


def as_raw_key(key):
    """A PRNG key as raw ``uint32`` key data (a typed key is unwrapped, raw data passes).

    The same random numbers either way (threefry). Works on traced keys too. Measured on the
    2-core machine: the filter step computing with a typed key (``jax.random.key``) took
    75 ms against 42 ms with its raw data, same state and scans, while unwrapping the typed
    key first thing inside the compiled function is as fast as raw data (21 ms each, S = 40,
    loop grid), so :func:`jaxslam.filter.make_filter`'s step and the planner's reward call
    this at the top of their compiled functions.
    """
    import jax
    import jax.numpy as jnp

    if hasattr(key, "dtype") and jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(key)
    return key
