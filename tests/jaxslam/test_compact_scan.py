"""``jaxslam.spec.compact_scan``: a scan's real returns first, in fewer slots, for the filter.

The filter's eq. 3-4 sum over every slot of a padded scan, and padding adds exact zeros, so a
step on the compacted scan must give the step on the full scan up to the rounding of sums
taken in another order. The reference is the filter itself on the full scan (every slot, the
sensor's layout), step by step from the same state and key.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.mapping import filter_spec_for_log, simulate_log
from jaxslam import filter as F
from jaxslam.spec import Scan, compact_scan


def _scan(mask, seed=0):
    rng = np.random.default_rng(seed)
    m = len(mask)
    mask = np.asarray(mask, bool)
    return Scan(np.where(mask, rng.uniform(0.1, 2.0, m), 0.0).astype(np.float32),
                np.where(mask, rng.uniform(-3.0, 3.0, m), 0.0).astype(np.float32), mask)


def test_the_real_returns_come_first_in_their_order_in_a_multiple_of_the_quantum():
    mask = [0, 1, 1, 0, 0, 1, 0, 1, 1, 0]  # 5 returns of 10 slots
    scan = _scan(mask)
    got = compact_scan(scan, quantum=4)
    idx = np.flatnonzero(mask)
    assert got.mask.shape == (8,)  # the multiple of 4 that holds 5
    np.testing.assert_array_equal(got.mask, [True] * 5 + [False] * 3)
    np.testing.assert_array_equal(got.ranges[:5], scan.ranges[idx])
    np.testing.assert_array_equal(got.bearings[:5], scan.bearings[idx])
    assert got.ranges.dtype == np.float32 and got.mask.dtype == bool
    # Never more slots than the scan has; no return still leaves one quantum.
    assert compact_scan(scan, quantum=7).mask.shape == (7,)
    assert compact_scan(_scan([1, 1, 1, 0, 1, 1, 1, 1, 0, 0]), quantum=6).mask.shape == (10,)
    assert compact_scan(_scan([0] * 10), quantum=4).mask.shape == (4,)
    assert compact_scan(_scan([1] * 10), quantum=4).mask.shape == (10,)


def test_bad_arguments_are_named():
    scan = _scan([1, 0, 1])
    with pytest.raises(ValueError, match="quantum must be >= 1"):
        compact_scan(scan, quantum=0)
    three = Scan(*(a[None, None] for a in scan))
    with pytest.raises(ValueError, match=r"a scan \(M,\) or a stack of scans \(T, M\)"):
        compact_scan(three)


def test_a_stack_of_scans_keeps_one_slot_count_that_of_its_fullest():
    masks = [[1, 0, 0, 1, 0, 0, 0, 0, 0, 0], [0, 1, 1, 1, 1, 0, 1, 0, 0, 0]]  # 2 and 5
    scans = [_scan(mk, seed) for seed, mk in enumerate(masks)]
    stack = Scan(*(np.stack(a) for a in zip(*scans)))
    got = compact_scan(stack, quantum=3)
    assert got.mask.shape == (2, 6)
    for row, one in enumerate(scans):
        alone = compact_scan(one, quantum=6)  # the same six slots as a single scan
        for a, b in zip(got, alone):
            np.testing.assert_array_equal(a[row], b)


@pytest.fixture(scope="module")
def office():
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        log = simulate_log(f"{d}/log.npz", "paper-office", seed=1, steps=12)
    return log


@pytest.mark.parametrize("proposal", ["gmapping", "motion"])
def test_a_filter_step_on_the_compacted_scan_is_the_step_on_the_full_scan(office, proposal):
    """Poses, weights and maps agree to float32 rounding (not bit for bit: the sums over the
    returns are taken in another order), at every step of a short paper-office run, with
    the missions' proposal and with the note's."""
    log = office
    spec = filter_spec_for_log(log, n_particles=8)
    spec = dataclasses.replace(spec, proposal=proposal, refine_steps=3 if proposal == "gmapping"
                               else 0)
    params = log.sensor.params()._replace(likelihood_temperature=jnp.float32(15.0))
    init, step = F.make_filter(spec, donate=False)
    state = init()
    ctrl = np.concatenate([np.zeros((1, 2)), log.controls]).astype(np.float32)
    key = jax.random.PRNGKey(3)
    m = np.asarray(log.scans.mask).shape[1]
    for k in range(8):
        full = Scan(*(np.asarray(a)[k] for a in log.scans))
        small = compact_scan(full, quantum=64)
        assert small.mask.shape[0] < m and small.mask.shape[0] % 64 == 0
        kk = jax.random.fold_in(key, k)
        u = jnp.asarray(ctrl[k])
        want, winfo = step(kk, state, u, Scan(*map(jnp.asarray, full)), params)
        got, ginfo = step(kk, state, u, Scan(*map(jnp.asarray, small)), params)
        # Measured: poses within 1e-6, log weights 1e-4, log-odds 5e-4 (a hit cell's eq. 3
        # term moves by (d / sigma_r^2) times the pose's rounding). A return lost or counted
        # twice would move a pose by a good part of a cell (0.02) and a cell's log-odds by at
        # least |log(1 - P_d)| = 1.6.
        np.testing.assert_allclose(got.poses, want.poses, rtol=0, atol=1e-5)
        np.testing.assert_allclose(got.log_weights, want.log_weights, rtol=0, atol=1e-3)
        np.testing.assert_allclose(got.logodds, want.logodds, rtol=0, atol=5e-3)
        np.testing.assert_allclose(ginfo.log_likelihoods, winfo.log_likelihoods, rtol=1e-5,
                                   atol=1e-2)
        state = want


@pytest.mark.parametrize("slots", [128, 0])
def test_map_log_hands_each_chunk_its_scans_compacted(office, monkeypatch, slots):
    """``map_log(scan_slots=128)`` gives each compiled call its scans with the returns first,
    in the multiple of 128 that holds the fullest; ``0`` the log's padded scans."""
    from experiments import mapping

    log = office
    spec = filter_spec_for_log(log, n_particles=4)
    calls = []
    run = mapping._RUN

    def record(key, state, controls, scans, params, spec, *acting):
        calls.append(scans)
        return run(key, state, controls, scans, params, spec, *acting)

    monkeypatch.setattr(mapping, "_RUN", record)
    mapping.map_log(jax.random.PRNGKey(0), log, log.sensor.params(), spec, steps=6, chunk=4,
                    scan_slots=slots)
    full = np.asarray(log.scans.mask).shape[1]
    masks = np.asarray(log.scans.mask)[:7]
    starts = [0, 4, 5, 6]  # one chunk of 4, then the remainder one scan at a time
    assert [c.mask.shape[0] for c in calls] == [4, 1, 1, 1]
    for start, c in zip(starts, calls):
        want = masks[start:start + c.mask.shape[0]]
        n = want.sum(axis=1)
        if slots == 0:
            assert c.mask.shape[1] == full
            np.testing.assert_array_equal(np.asarray(c.mask), want)
            continue
        assert c.mask.shape[1] == min(full, 128 * -(-int(n.max()) // 128))
        np.testing.assert_array_equal(np.asarray(c.mask).sum(axis=1), n)
        assert all(np.asarray(c.mask)[i, :k].all() for i, k in enumerate(n))
    with pytest.raises(ValueError, match="scan_slots must be >= 0"):
        mapping.map_log(jax.random.PRNGKey(0), log, log.sensor.params(), spec, steps=2,
                        scan_slots=-1)
