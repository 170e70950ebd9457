"""kernels/accumulate.py: the warp-aggregated adds give the per-body sums of all contributions.

Threads add to few bodies in runs (as a pair's sub-contacts do), to bodies all their own, and from
divergent branches (only some threads of a warp add), with looping threads that reach the add at
different iterations. Against float64 sums on the host: on CUDA the grouping of the terms differs
from the host's order, so the tolerance is a few ulps of the sum of |terms| (1e-13 relative);
on the CPU the add is sequential and in order, so it is exact to the host's left-to-right sum
within the same bound."""
from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from dpdem_warp.kernels.accumulate import add_count, add_scalar, add_wrench

N_ITEMS = 5000


@wp.kernel
def scatter(body: wp.array(dtype=wp.int32), force: wp.array(dtype=wp.vec3d), torque: wp.array(dtype=wp.vec3d),
            take: wp.array(dtype=wp.int32), f: wp.array(dtype=wp.vec3d), t: wp.array(dtype=wp.vec3d),
            s: wp.array(dtype=wp.float64), workers: int):
    i = wp.tid()
    while i < body.shape[0]:
        if take[i] != 0:
            add_wrench(f, t, body[i], force[i], torque[i])
            add_scalar(s, body[i], force[i][0])
        i += workers


@pytest.mark.parametrize("pattern", ["runs", "distinct", "few"])
@pytest.mark.parametrize("workers", [N_ITEMS, 333])
def test_aggregated_adds_sum_every_contribution(device, pattern, workers):
    if not wp.get_device(device).is_cuda and workers != N_ITEMS:
        pytest.skip("the CPU launch is one looping thread whatever the GPU thread count")
    rng = np.random.default_rng(3)
    n_bodies = 400
    if pattern == "runs":  # runs of 1..8 items per body, as a pair's entries
        body = np.repeat(rng.integers(0, n_bodies, N_ITEMS), rng.integers(1, 9, N_ITEMS))[:N_ITEMS]
    elif pattern == "distinct":
        body = rng.permutation(N_ITEMS) % n_bodies
    else:
        body = rng.integers(0, 3, N_ITEMS)
    force = rng.normal(0.0, 1.0, (N_ITEMS, 3)) * 10.0 ** rng.uniform(-3, 3, (N_ITEMS, 1))
    torque = rng.normal(0.0, 1.0, (N_ITEMS, 3))
    take = (rng.random(N_ITEMS) < 0.7).astype(np.int32)  # divergent: some threads skip the add
    f = wp.array(rng.normal(0.0, 1.0, (n_bodies, 3)), dtype=wp.vec3d, device=device)  # adds onto what is there
    t = wp.zeros(n_bodies, dtype=wp.vec3d, device=device)
    s = wp.zeros(n_bodies, dtype=wp.float64, device=device)
    f0 = f.numpy().copy()
    arr = lambda a, dt: wp.array(a, dtype=dt, device=device)
    w = workers if wp.get_device(device).is_cuda else 1  # launching.loop_workers
    wp.launch(scatter, w, [arr(body.astype(np.int32), wp.int32), arr(force, wp.vec3d), arr(torque, wp.vec3d),
                           arr(take, wp.int32), f, t, s, w], device=device)
    m = take != 0
    want_f, want_t, want_s = f0.copy(), np.zeros((n_bodies, 3)), np.zeros(n_bodies)
    scale_f, scale_t = np.abs(f0).copy(), np.zeros((n_bodies, 3))
    for k in np.flatnonzero(m):
        want_f[body[k]] += force[k]
        want_t[body[k]] += torque[k]
        want_s[body[k]] += force[k, 0]
        scale_f[body[k]] += np.abs(force[k])
        scale_t[body[k]] += np.abs(torque[k])
    assert np.all(np.abs(f.numpy() - want_f) <= 1e-13 * scale_f + 1e-300)
    assert np.all(np.abs(t.numpy() - want_t) <= 1e-13 * scale_t + 1e-300)
    assert np.all(np.abs(s.numpy() - want_s) <= 1e-13 * scale_f[:, 0] + 1e-300)
    # bodies no thread added to are untouched
    untouched = np.setdiff1d(np.arange(n_bodies), body[m])
    assert np.array_equal(f.numpy()[untouched], f0[untouched])


@wp.kernel
def reserve_places(index: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32),
                   tally: wp.array(dtype=wp.int32), place: wp.array(dtype=wp.int32), workers: int):
    i = wp.tid()
    while i < index.shape[0]:
        place[i] = add_count(tally, index[i], count[i])
        i += workers


@pytest.mark.parametrize("pattern", ["runs", "distinct", "few"])
@pytest.mark.parametrize("workers", [N_ITEMS, 333])
def test_aggregated_count_gives_disjoint_places(device, pattern, workers):
    """add_count, as the vertex screen takes places in its queue (all threads on a
    few indices: "few") and as a count would in per-pair ranges ("runs"): every index's tally
    ends at the sum of its counts (exact: integers), and the places its threads got are the
    starts of disjoint runs that tile [start, start + sum). On the CPU the places are the
    running sums in thread order."""
    if not wp.get_device(device).is_cuda and workers != N_ITEMS:
        pytest.skip("the CPU launch is one looping thread whatever the GPU thread count")
    rng = np.random.default_rng(4)
    n_idx = 400
    if pattern == "runs":  # runs of 1..8 items per pair, as a pair's edge items
        index = np.repeat(rng.integers(0, n_idx, N_ITEMS), rng.integers(1, 9, N_ITEMS))[:N_ITEMS]
    elif pattern == "distinct":
        index = rng.permutation(N_ITEMS) % n_idx
    else:
        index = rng.integers(0, 3, N_ITEMS)
    count = np.where(rng.random(N_ITEMS) < 0.6, 0, rng.integers(1, 6, N_ITEMS))  # most items pass nothing
    start = rng.integers(0, 50, n_idx)  # adds onto what is there
    tally = wp.array(start.astype(np.int32), dtype=wp.int32, device=device)
    place = wp.zeros(N_ITEMS, dtype=wp.int32, device=device)
    w = workers if wp.get_device(device).is_cuda else 1
    arr = lambda a: wp.array(a.astype(np.int32), dtype=wp.int32, device=device)
    wp.launch(reserve_places, w, [arr(index), arr(count), tally, place, w], device=device)
    got = place.numpy()
    want_total = start + np.bincount(index, weights=count, minlength=n_idx).astype(np.int64)
    assert np.array_equal(tally.numpy(), want_total)
    for k in range(n_idx):
        mine = np.flatnonzero((index == k) & (count > 0))
        order = np.argsort(got[mine], kind="stable")
        runs = count[mine][order]
        assert np.array_equal(got[mine][order], start[k] + np.cumsum(runs) - runs)
    if not wp.get_device(device).is_cuda:  # in thread order
        running = start.astype(np.int64).copy()
        for i in range(N_ITEMS):
            assert got[i] == running[index[i]]
            running[index[i]] += count[i]
