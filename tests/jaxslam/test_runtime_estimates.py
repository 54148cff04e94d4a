"""The allocator setting (``jaxslam.runtime``) and the particle-averaged map estimate."""

from __future__ import annotations

import os
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam import filter as F
from jaxslam.spec import FilterSpec, GridSpec

PROBE = "from jaxslam.runtime import retain_freed_memory; print(retain_freed_memory())"


def _probe(env_value):
    env = dict(os.environ)
    env.pop("JAXSLAM_RETAIN_MEMORY", None)
    if env_value is not None:
        env["JAXSLAM_RETAIN_MEMORY"] = env_value
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True,
                         env=env, timeout=120, check=True).stdout.split()
    return out[-1] == "True"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt only")
def test_retain_freed_memory_applies_on_glibc_and_can_be_turned_off():
    import platform

    if platform.libc_ver()[0] != "glibc":
        pytest.skip("not glibc")
    assert _probe(None) is True
    assert _probe("0") is False


THREAD_CHURN = r"""
import ctypes, resource, sys, threading
from jaxslam import runtime
libc = ctypes.CDLL("libc.so.6")
if sys.argv[1] == "retain":
    print(runtime.retain_freed_memory())
else:  # the setting before M_TOP_PAD: the mmap and trim thresholds only
    print(libc.mallopt(runtime._M_MMAP_THRESHOLD, runtime._MMAP_THRESHOLD) == 1
          and libc.mallopt(runtime._M_TRIM_THRESHOLD, runtime._TRIM_THRESHOLD) == 1)
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
faults = []

def work():
    # Three 24 MiB blocks overflow one 64 MiB heap of this thread's arena, as a mission's
    # filter step does: a second heap is made, emptied and (unless kept) unmapped again.
    for _ in range(6):
        f = resource.getrusage(1).ru_minflt  # RUSAGE_THREAD
        blocks = [libc.malloc(24 << 20) for _ in range(3)]
        for b in blocks:
            ctypes.memset(b, 1, 24 << 20)
        for b in blocks:
            libc.free(b)
        faults.append(resource.getrusage(1).ru_minflt - f)

t = threading.Thread(target=work)
t.start()
t.join()
print(" ".join(map(str, faults)))
"""


def _thread_faults(mode):
    env = dict(os.environ)
    env.pop("JAXSLAM_RETAIN_MEMORY", None)
    out = subprocess.run([sys.executable, "-c", THREAD_CHURN, mode], capture_output=True,
                         text=True, env=env, timeout=120, check=True).stdout.split("\n")
    return out[0] == "True", [int(v) for v in out[1].split()]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt only")
def test_retained_memory_is_not_faulted_in_again_in_a_thread():
    """The churn that cost a mission's step 10,830 page faults: a thread's 72 MiB of blocks,
    touched, freed, allocated again. With the setting the memory is faulted in once (the
    first round: 72 MiB is 18,432 pages); with the thresholds alone (the setting before
    ``M_TOP_PAD``) the thread arena's second heap is unmapped when it empties, and its
    24 MiB (6,144 pages) are faulted in again in every round."""
    import platform

    if platform.libc_ver()[0] != "glibc":
        pytest.skip("not glibc")
    pages = 3 * (24 << 20) // 4096
    applied, faults = _thread_faults("retain")
    assert applied and faults[0] >= 0.9 * pages
    assert max(faults[1:]) < 0.05 * pages, faults
    applied, faults = _thread_faults("thresholds")
    assert applied and min(faults[1:]) >= 0.9 * pages / 3, faults


@pytest.mark.parametrize("weighted", [False, True])
def test_map_estimate_equals_the_float64_average(weighted):
    rng = np.random.default_rng(3)
    s, h, w = 7, 13, 11
    spec = FilterSpec(grid=GridSpec(height=h, width=w), n_particles=s)
    lo = rng.normal(0.0, 4.0, (s, h, w))
    lw = rng.normal(0.0, 1.0, s)
    lw -= np.log(np.sum(np.exp(lw)))
    state = F.FilterState(jnp.asarray(lw, jnp.float32), jnp.zeros((s, 3), jnp.float32),
                          jnp.asarray(lo, jnp.float32))
    got = np.asarray(F.map_estimate(state, spec, weighted=weighted), np.float64)
    prob = 1.0 / (1.0 + np.exp(-lo))
    wts = np.exp(lw) if weighted else np.full(s, 1.0 / s)
    want = np.einsum("s,shw->hw", wts, prob)
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-6)


def test_typed_and_raw_keys_give_the_same_step_and_one_compile_each():
    """``make_filter``'s step unwraps a typed key inside the compiled function
    (``as_raw_key``): the same random numbers as its raw data; a typed and a raw key are two
    argument types, so one compilation each, and no more when called again."""
    import jax

    from jaxslam.runtime import as_raw_key
    from jaxslam.spec import Scan, SensorSpec, default_params

    spec = FilterSpec(grid=GridSpec(height=20, width=20), sensor=SensorSpec(n_beams=8),
                      n_particles=4, update_map=False)
    init, step = F.make_filter(spec, donate=False)
    m = spec.sensor.max_returns
    scan = Scan(jnp.full((m,), 0.1), jnp.zeros((m,)), jnp.zeros((m,), bool))
    typed = jax.random.fold_in(jax.random.key(3), 7)
    raw = jax.random.key_data(typed)
    assert as_raw_key(raw) is raw
    np.testing.assert_array_equal(np.asarray(as_raw_key(typed)), np.asarray(raw))
    u = jnp.array([0.05, 0.1])
    a, _ = step(typed, init(), u, scan, default_params())
    b, _ = step(raw, init(), u, scan, default_params())
    np.testing.assert_array_equal(np.asarray(a.poses), np.asarray(b.poses))
    assert float(np.ptp(np.asarray(a.poses)[:, 0])) > 0  # the motion noise was drawn
    assert step._cache_size() == 2
    step(jax.random.fold_in(typed, 1), init(), u, scan, default_params())
    step(jax.random.key_data(jax.random.fold_in(typed, 2)), init(), u, scan, default_params())
    assert step._cache_size() == 2
