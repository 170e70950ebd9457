"""The per-step filters in float32 (kernels/planes_float32.py): each bound on float32's rounding
holds against float64 and is not vacuous, no edge pair (planes pass) or vertex entry (screen) that
float64 lets through is dropped, and a run with the float32 filters ends in the state of one with
float64's."""
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import warp as wp

from dpdem_warp.kernels import contact as ck
from dpdem_warp.kernels import planes_float32 as p32
from dpdem_warp.kernels.contact_candidates import b_edge_hit, beyond_a_plane, planes_allow, posed_edge_item
from dpdem_warp.kernels.narrow_phase import bounding_reach
from dpdem_warp.kernels.geometry import ShapeGeometry
from dpdem_warp.scene import SceneError, build_scene, parse_scene

sys.path.insert(0, os.path.dirname(__file__))
from dem_scenes import assert_same_motion, falling_pour  # noqa: E402
from pair_samples import MAX_EDGES, pair_arrays, pair_test_geometry, random_pairs, unit  # noqa: E402

U = 2.0**-24


@wp.kernel
def terms_both_ways(a0: wp.array(dtype=wp.vec3d), d1: wp.array(dtype=wp.vec3d), b0: wp.array(dtype=wp.vec3d),
                    d2: wp.array(dtype=wp.vec3d), a0_32: wp.array(dtype=wp.vec3f), d1_32: wp.array(dtype=wp.vec3f),
                    b0_32: wp.array(dtype=wp.vec3f), d2_32: wp.array(dtype=wp.vec3f),
                    err: wp.array(dtype=wp.vec4f), out: wp.array2d(dtype=wp.float64)):
    """Per segment pair: edge_vs_edge's den, s, t in float64 ([0:3]) and float32 ([3:6]), the
    float32 bounds ([6:9]) and the float32 parallel flag ([9]); err: the inputs' error radii."""
    i = wp.tid()
    x = d1[i]
    y = d2[i]
    r = a0[i] - b0[i]
    aa = wp.dot(x, x)
    ee = wp.dot(y, y)
    bb = wp.dot(x, y)
    cc = wp.dot(x, r)
    ff = wp.dot(y, r)
    out[i, 0] = aa * ee - bb * bb
    out[i, 1] = bb * ff - cc * ee
    out[i, 2] = aa * ff - bb * cc
    e = err[i]
    t = p32.edge_terms32(a0_32[i], d1_32[i], b0_32[i], d2_32[i], e[0], e[1], e[2], e[3])
    out[i, 3] = wp.float64(t.den)
    out[i, 4] = wp.float64(t.s)
    out[i, 5] = wp.float64(t.t)
    out[i, 6] = wp.float64(t.e_den)
    out[i, 7] = wp.float64(t.e_s)
    out[i, 8] = wp.float64(t.e_t)
    out[i, 9] = wp.float64(t.parallel)


def perturbed32(x, radius, rng):
    """x moved by less than radius and rounded to float32, with the bound that covers both."""
    moved = x + unit(rng, len(x)) * (radius * rng.random(len(x)))[:, None]
    return moved.astype(np.float32), radius + U * np.linalg.norm(x, axis=1)


def test_edge_terms_stay_within_their_bounds(device):
    """40,000 segment pairs about the crossing region (a fifth within 2 degrees of parallel, a tenth
    exactly parallel), 2-30 cm long, 1-3 m from the origin, their float32 inputs moved by up to the
    bounds the pass takes (A's edge rotated: 48 u of its length, 3 u of its reach more): every term
    of edge_vs_edge within its bound of float64's, and the largest error at least a twentieth of it
    (a bound loose enough to let most pairs through fails); float32 finds parallel only pairs that
    float64 does, and every exactly parallel one."""
    rng = np.random.default_rng(7)
    n = 40_000
    l1 = rng.uniform(0.02, 0.3, n)
    l2 = rng.uniform(0.02, 0.3, n)
    u1 = unit(rng, n)
    u2 = unit(rng, n)
    near = np.arange(n) % 5 == 1
    tilt = np.cross(u1[near], unit(rng, near.sum()))
    u2[near] = u1[near] + np.radians(2.0) * rng.random((near.sum(), 1)) * tilt / np.linalg.norm(tilt, axis=1)[:, None]
    exact = np.arange(n) % 10 == 3
    u2[exact] = u1[exact] * np.where(rng.random(exact.sum()) < 0.5, -1.0, 1.0)[:, None]
    u2 /= np.linalg.norm(u2, axis=1, keepdims=True)
    d1, d2 = u1 * l1[:, None], u2 * l2[:, None]
    # exactly parallel: d1 in float32's numbers, d2 = -2 d1 or d1, so that d2's float32 copy is exact
    d1[exact] = d1[exact].astype(np.float32)
    d2[exact] = d1[exact] * np.where(rng.random(exact.sum()) < 0.5, -2.0, 1.0)[:, None]
    centre = unit(rng, n) * rng.uniform(1.0, 3.0, (n, 1))
    # closest points near the segments' ends and middles, up to 5 cm apart
    a0 = centre - rng.uniform(-0.2, 1.2, (n, 1)) * d1
    b0 = centre + unit(rng, n) * rng.uniform(0.0, 0.05, (n, 1)) - rng.uniform(-0.2, 1.2, (n, 1)) * d2
    reach = np.linalg.norm(a0, axis=1) + l1
    a0_32, e_a0 = perturbed32(a0, 48 * U * l1 + 3 * U * reach, rng)
    d1_32, e1 = perturbed32(d1, 48 * U * l1, rng)
    b0_32, e_b0 = perturbed32(b0, np.zeros(n), rng)
    d2_32, e2 = perturbed32(d2, np.zeros(n), rng)

    def arr(a, dtype):
        return wp.array(np.ascontiguousarray(a), dtype=dtype, device=device)
    out = wp.zeros((n, 10), dtype=wp.float64, device=device)
    err = np.stack([e_a0, e1, e_b0, e2], axis=1).astype(np.float32)
    wp.launch(terms_both_ways, n, [arr(a0, wp.vec3d), arr(d1, wp.vec3d), arr(b0, wp.vec3d), arr(d2, wp.vec3d),
                                   arr(a0_32, wp.vec3f), arr(d1_32, wp.vec3f), arr(b0_32, wp.vec3f),
                                   arr(d2_32, wp.vec3f), arr(err, wp.vec4f), out], device=device)
    o = out.numpy()
    ratio = np.abs(o[:, 3:6] - o[:, 0:3]) / o[:, 6:9]
    worst = ratio.max(axis=0)
    assert (worst <= 1.0).all(), f"den, s, t errors over their bounds: {worst}"
    assert (worst >= 0.05).all(), f"bounds over 20 times the largest error: {worst}"
    aa = (d1 * d1).sum(axis=1)
    ee = (d2 * d2).sum(axis=1)
    parallel64 = o[:, 0] <= 1e-10 * aa * ee
    parallel32 = o[:, 9] == 1
    assert not (parallel32 & ~parallel64).any()
    assert parallel32[exact].all() and exact.sum() > 3000


@wp.func
def tally(counts: wp.array(dtype=wp.int32), ok64: bool, ok32: bool) -> bool:
    """counts [0] float64 lets it through, [1] float32 does, [2] float64 does and float32 not
    (returned: the wrong refusal)."""
    if ok64:
        wp.atomic_add(counts, 0, 1)
    if ok32:
        wp.atomic_add(counts, 1, 1)
    if ok64 and not ok32:
        wp.atomic_add(counts, 2, 1)
        return True
    return False


@wp.kernel
def edge_pairs_both_ways(geom: ShapeGeometry, sa: wp.array(dtype=wp.int32), sb: wp.array(dtype=wp.int32),
                         xa: wp.array(dtype=wp.vec3d), qa: wp.array(dtype=wp.quatd), xb: wp.array(dtype=wp.vec3d),
                         qb: wp.array(dtype=wp.quatd), counts: wp.array(dtype=wp.int32),
                         refused: wp.array(dtype=wp.int32)):
    """Every edge pair (ea, eb) of pair i: counts [0] float64 lets it through (edge_vs_edge and
    planes_allow), [1] float32 does (edge_pair_may_pass), [2] float64 does and float32 not (refused:
    the last such pair's index)."""
    i, ea, eb = wp.tid()
    a = sa[i]
    b = sb[i]
    if ea >= geom.edge_count[a] or eb >= geom.edge_count[b]:
        return
    p = ck.pose_of(a, b, xa[i], qa[i], xb[i], qb[i])
    it = posed_edge_item(geom, p, 0, ea)
    eh = b_edge_hit(geom, it, eb)
    ok64 = eh.valid != 0 and planes_allow(geom, it, eh)
    ok32 = p32.edge_pair_may_pass(geom, a, b, p32.pair_frame32(geom, p), ea, eb)
    if tally(counts, ok64, ok32):
        refused[0] = (i * MAX_EDGES + ea) * MAX_EDGES + eb


def edge_pair_counts(geom, pairs, device):
    """edge_pairs_both_ways over these pairs (random_pairs' arrays): (float64 lets through, float32
    does, float64 does and float32 not, the last such (pair, ea, eb))."""
    counts = wp.zeros(3, dtype=wp.int32, device=device)
    refused = wp.full(1, -1, dtype=wp.int32, device=device)
    wp.launch(edge_pairs_both_ways, (len(pairs[0]), MAX_EDGES, MAX_EDGES),
              [geom, *pair_arrays(pairs, device), counts, refused], device=device)
    at = int(refused.numpy()[0])
    return (*(int(c) for c in counts.numpy()), (at // MAX_EDGES**2, at // MAX_EDGES % MAX_EDGES, at % MAX_EDGES))


@pytest.mark.parametrize("offset", [0.0, 1.0e3, 1.0e5])
def test_no_edge_pair_that_float64_lets_through_is_refused(device, offset):
    """Every edge pair of 6,000 random pairs of five shapes (grains, a slab, a wall; overlapping
    deeply to just apart), about the origin, 1 km and 100 km from it: none that float64 lets
    through is refused by the float32 tests. Of the pairs at random orientations, float32 lets
    through at most 1 % more (a plane test turned the wrong way let through three times as many on
    the settled pile). A quarter of the pairs have equal orientations, the second body along a face
    axis: exactly parallel edges (refused), and edges of one meeting the other's ends (a closest
    point exactly at an end, which float32 cannot tell from just inside: let through)."""
    geom = pair_test_geometry(device)
    assert geom.edge_count.numpy().max() <= MAX_EDGES
    pairs = random_pairs(geom.bound.numpy(), 6000, np.array([offset, -2.0 * offset, 0.5 * offset]),
                         np.random.default_rng(11))
    aligned = np.arange(6000) % 4 == 0
    for name, keep in (("random orientations", ~aligned), ("aligned", aligned)):
        n64, n32, wrong, at = edge_pair_counts(geom, [a[keep] for a in pairs], device)
        assert wrong == 0, f"{name}: {wrong} edge pairs refused that float64 lets through, e.g. (pair, ea, eb) = {at}"
        assert n64 > 4000 and n64 <= n32, (name, n64, n32)
        if name == "random orientations":
            assert n32 <= 1.01 * n64, (n64, n32)


@wp.kernel
def vertices_both_ways(geom: ShapeGeometry, sa: wp.array(dtype=wp.int32), sb: wp.array(dtype=wp.int32),
                       xa: wp.array(dtype=wp.vec3d), qa: wp.array(dtype=wp.quatd), xb: wp.array(dtype=wp.vec3d),
                       qb: wp.array(dtype=wp.quatd), counts: wp.array(dtype=wp.int32),
                       dropped: wp.array(dtype=wp.int32)):
    """Vertex sub-contact k of pair i (k < V_A + V_B): counts [0] float64's screen keeps it (bounding
    reach and plane tests), [1] vertex_may_touch32 does, [2] float64 does and float32 not."""
    i, k = wp.tid()
    a = sa[i]
    b = sb[i]
    if k >= geom.vert_count[a] + geom.vert_count[b]:
        return
    v = ck.vertex_side(geom, ck.pose_of(a, b, xa[i], qa[i], xb[i], qb[i]), k)
    q = ck.vertex_point(geom, v)
    gap = geom.radius[v.sv] + geom.radius[v.sp]
    ok64 = not (wp.length(q) > bounding_reach(geom, v.sp, gap) or beyond_a_plane(geom, v.sp, q, gap))
    ok32 = p32.vertex_may_touch32(geom, v, gap)
    if tally(counts, ok64, ok32):
        dropped[0] = i * 2 * MAX_EDGES + k


@pytest.mark.parametrize("offset", [0.0, 1.0e5])
def test_no_vertex_entry_that_float64_keeps_is_dropped(device, offset):
    """Every vertex sub-contact (both sides) of 20,000 random pairs of the five shapes, about the
    origin and 100 km from it: none that float64's screen keeps (bounding reach, face planes) is
    dropped by vertex_may_touch32, and it keeps at most 1 % more."""
    geom = pair_test_geometry(device)
    assert (geom.vert_count.numpy() <= 2 * MAX_EDGES).all()
    n = 20_000
    pairs = random_pairs(geom.bound.numpy(), n, np.array([offset, 0.3 * offset, -offset]), np.random.default_rng(13))
    counts = wp.zeros(3, dtype=wp.int32, device=device)
    dropped = wp.full(1, -1, dtype=wp.int32, device=device)
    wp.launch(vertices_both_ways, (n, 2 * MAX_EDGES),
              [geom, *pair_arrays(pairs, device), counts, dropped], device=device)
    n64, n32, wrong = (int(c) for c in counts.numpy())
    at = int(dropped.numpy()[0])
    assert wrong == 0, f"{wrong} vertex entries dropped that float64 keeps, e.g. (pair, k) = {divmod(at, 2 * MAX_EDGES)}"
    assert n64 > 20_000
    assert n64 <= n32 <= 1.01 * n64, (n64, n32)


@wp.kernel
def frame_errors(geom: ShapeGeometry, sa: wp.array(dtype=wp.int32), sb: wp.array(dtype=wp.int32),
                 xa: wp.array(dtype=wp.vec3d), qa: wp.array(dtype=wp.quatd), xb: wp.array(dtype=wp.vec3d),
                 qb: wp.array(dtype=wp.quatd), out: wp.array(dtype=wp.float32, ndim=3)):
    """Per pair i and edge k of A (or vertex k of B): the float32 error over its bound of [0] A's
    edge origin in B's frame, [1] its vector, [2] B's vertex k in A's frame."""
    i, k = wp.tid()
    a = sa[i]
    b = sb[i]
    p = ck.pose_of(a, b, xa[i], qa[i], xb[i], qb[i])
    f = p32.pair_frame32(geom, p)
    if k < geom.edge_count[a]:
        it = posed_edge_item(geom, p, 0, k)
        e = geom.edge_start[a] + k
        o32 = wp.quat_rotate(f.R_ab, geom.edge_origin32[e]) + f.t_ab
        d32 = wp.quat_rotate(f.R_ab, geom.edge_delta32[e])
        out[i, k, 0] = wp.float32(wp.length(wp.vec3d(o32) - it.a0)) / f.e_a
        out[i, k, 1] = wp.float32(wp.length(wp.vec3d(d32) - it.d)) / (p32.VEC_U * wp.length(d32))
    if k < geom.vert_count[b]:
        v = geom.vert[geom.vert_start[b] + k]
        p64 = wp.quat_rotate(p.fr.R_ba, v) + p.fr.t_ba
        v32 = wp.vec3f(v)
        q32 = wp.quat_rotate(f.R_ba, v32) + f.t_ba
        lv = wp.length(v32)
        bound = p32.VEC_U * lv + wp.float32(3.0) * p32.U32 * (lv + wp.length(f.t_ba))
        out[i, k, 2] = wp.float32(wp.length(wp.vec3d(q32) - p64)) / bound


def test_frame_errors_stay_within_their_bounds(device):
    """The pair's frame in float64 rounded to float32, at 3,000 random pairs about the origin, 1 km
    and 100 km from it: A's edge origins within VEC_U bound_A + 3 u (|t_ab| + bound_A) of float64's
    in B's frame, its vectors within VEC_U of their length, B's points within VEC_U of their length
    + 3 u (|t_ba| + length) in A's frame (each bound below 1, the largest errors above a twentieth
    of them)."""
    geom = pair_test_geometry(device)
    rng = np.random.default_rng(5)
    worst = np.zeros(3)
    for offset in (0.0, 1.0e3, 1.0e5):
        n = 1000
        pairs = random_pairs(geom.bound.numpy(), n, np.full(3, offset), rng)
        out = wp.zeros((n, MAX_EDGES, 3), dtype=wp.float32, device=device)
        wp.launch(frame_errors, (n, MAX_EDGES),
                  [geom, *pair_arrays(pairs, device), out],
                  device=device)
        worst = np.maximum(worst, out.numpy().reshape(-1, 3).max(axis=0))
    assert (worst <= 1.0).all(), f"frame errors over their bounds (origin, vector, B's point): {worst}"
    assert (worst >= 0.05).all(), f"frame bounds over 20 times the largest error: {worst}"


def test_a_run_with_the_float32_filters_ends_where_float64_ends(device, landed_pour):
    """200 steps of the landed pour (impacts, sliding, listings and rebuilds among them) with the
    filters' plane tests (planes pass, screen) in float32 and in float64 (Simulator
    filter_precision) end in the same state (CPU: bit for bit;
    CUDA: to 1e-12, the atomics' order): the pairs and entries only float32 lets through get no
    force. float32 lets through more edge pairs and vertex entries, by less than 10 % and 2 %."""
    arrays, scalars = landed_pour(device)
    runs = []
    for precision in ("float32", "float64"):
        sim = falling_pour(device, list_margin=3e-3, filter_precision=precision)
        sim.restore(arrays, scalars)
        edges = screened = 0
        for _ in range(200):
            sim.step()
            used = sim.collision.hist[sim.collision.parity].used.numpy()
            edges += int(used[1])
            screened += int(used[2])
        runs.append((sim, edges, screened))
    (s32, e32, v32), (s64, e64, v64) = runs
    assert e64 > 20_000 and v64 > 20_000
    assert e64 <= e32 <= 1.1 * e64, (e32, e64)
    assert v64 <= v32 <= 1.02 * v64, (v32, v64)
    assert_same_motion(s32, s64, device)


def test_filter_precision_is_checked():
    """An unknown filter precision is refused when the simulator is made, naming the field and the choices."""
    with pytest.raises(ValueError, match="filter_precision = 'float16'.*float64.*float32"):
        falling_pour("cpu", filter_precision="float16")


def test_scene_files_choose_the_filter_precision():
    """[contact] filter_precision in a scene file reaches the Simulator; a value outside the two is
    refused naming the key, its line and the choices."""
    text = (Path(__file__).parents[1] / "scenes" / "pour.toml").read_text()
    assert "[contact]\n" in text
    with pytest.raises(SceneError, match=r":16: \[contact\] filter_precision='float16' is out of range: allowed "
                                         "float64 or float32"):
        parse_scene(text.replace("[contact]\n", '[contact]\nfilter_precision = "float16"\n'))
    cfg = parse_scene(text.replace("[contact]\n", '[contact]\nfilter_precision = "float32"\n'))
    assert build_scene(cfg)[2]["filter_precision"] == "float32"
    assert build_scene(parse_scene(text))[2]["filter_precision"] == "float64"
