"""The planes pass's tests widened for a bounded motion (kernels/planes_widened.py, which the
listing uses to keep crossing pairs): an edge pair the exact planes pass lets through
(edge_vs_edge and planes_allow) after rigid motions of the two bodies within the margins its test
was given was let through by the widened test at the poses before the motions. Random pairs of
five shapes from deep overlap to just apart (a quarter with exactly parallel edges), A moved by
margins from 1e-7 to 1e-1 of its bounding radius and, in half the pairs, B too; the margins are
exactly what the motions used, so the test allows no slack beyond the widened tests' own. Then a
run: the listing that uses the widened tests keeps every edge pair and vertex that touches."""
import os
import sys

import numpy as np
import pytest
import warp as wp
from scipy.spatial.transform import Rotation

from dpdem_warp.kernels import contact as ck
from dpdem_warp.kernels.contact_candidates import (EDGE_BITS, EdgeListing, EdgeWork, b_edge_hit, planes_allow,
                                                   posed_edge_item)
from dpdem_warp.kernels.planes_widened import edge_pair_may_pass_within, pair_motion
from dpdem_warp.kernels.geometry import ShapeGeometry
from dpdem_warp.kernels.narrow_phase import feature_tolerance, vertex_vs_polyhedron

sys.path.insert(0, os.path.dirname(__file__))
from dem_scenes import falling_pour  # noqa: E402
from pair_samples import MAX_EDGES, pair_test_geometry, random_pairs, unit  # noqa: E402

N_PAIRS = 20_000
F64 = wp.float64


@wp.struct
class MovedPairs:
    """Pairs before and after both bodies' motions, and the margin of each motion [m]."""

    sa: wp.array(dtype=wp.int32)
    sb: wp.array(dtype=wp.int32)
    xa: wp.array(dtype=wp.vec3d)
    qa: wp.array(dtype=wp.quatd)
    xa_moved: wp.array(dtype=wp.vec3d)
    qa_moved: wp.array(dtype=wp.quatd)
    xb: wp.array(dtype=wp.vec3d)
    qb: wp.array(dtype=wp.quatd)
    xb_moved: wp.array(dtype=wp.vec3d)
    qb_moved: wp.array(dtype=wp.quatd)
    margin: wp.array(dtype=wp.float64)
    margin_b: wp.array(dtype=wp.float64)


@wp.func
def exact_edge_pass(geom: ShapeGeometry, p: ck.PairPose, ea: int, eb: int) -> wp.vec2i:
    """The planes pass's tests of edge pair (ea, eb): (interior to both, let through)."""
    it = posed_edge_item(geom, p, 0, ea)
    eh = b_edge_hit(geom, it, eb)
    return wp.vec2i(eh.valid, wp.where(eh.valid != 0 and planes_allow(geom, it, eh), 1, 0))


@wp.func
def count(counts: wp.array(dtype=wp.int32), k: int, on: bool):
    if on:
        wp.atomic_add(counts, k, 1)


@wp.kernel
def edge_pairs_ahead(geom: ShapeGeometry, mp: MovedPairs, counts: wp.array(dtype=wp.int32),
                     missed: wp.array(dtype=wp.int32)):
    """Every edge pair (ea, eb) of pair i; counts: [0] let through after the motion, [1] before it,
    [2] after and not before, [3] by the widened test before it, [4] after and not by the widened
    test (missed: the last such), [5] interior to both at both poses and refused by the planes at
    both, [6] of those, let through by the widened test."""
    i, ea, eb = wp.tid()
    a = mp.sa[i]
    b = mp.sb[i]
    if ea >= geom.edge_count[a] or eb >= geom.edge_count[b]:
        return
    p = ck.pose_of(a, b, mp.xa[i], mp.qa[i], mp.xb[i], mp.qb[i])
    moved = ck.pose_of(a, b, mp.xa_moved[i], mp.qa_moved[i], mp.xb_moved[i], mp.qb_moved[i])
    after = exact_edge_pass(geom, moved, ea, eb)
    before = exact_edge_pass(geom, p, ea, eb)
    m = pair_motion(geom, a, b, wp.length(p.fr.t_ab) + geom.bound[a], mp.margin[i], mp.margin_b[i])  # all of A
    it = posed_edge_item(geom, p, 0, ea)
    ahead = edge_pair_may_pass_within(geom, p, it.a0, it.d, eb, m)
    count(counts, 0, after[1] != 0)
    count(counts, 1, before[1] != 0)
    count(counts, 2, after[1] != 0 and before[1] == 0)
    count(counts, 3, ahead)
    if after[1] != 0 and not ahead:
        wp.atomic_add(counts, 4, 1)
        missed[0] = (i * MAX_EDGES + ea) * MAX_EDGES + eb
    refused_by_planes = after[0] != 0 and before[0] != 0 and after[1] == 0 and before[1] == 0
    count(counts, 5, refused_by_planes)
    count(counts, 6, refused_by_planes and ahead)


def rigid_moves(rng, x, q, bound, margin):
    """Each body moved by a translation and a rotation about its centre of margin |translation| +
    bound × angle (a fifth only rotated): (x', q')."""
    n = len(x)
    turned = rng.uniform(0.0, 1.0, n) * margin  # of the margin, the rotation's share
    turned[np.arange(n) % 5 == 2] = margin[np.arange(n) % 5 == 2]
    x_moved = x + unit(rng, n) * (margin - turned)[:, None]
    q_moved = (Rotation.from_rotvec(unit(rng, n) * (turned / bound)[:, None]) * Rotation.from_quat(q)).as_quat()
    return x_moved, q_moved


def moved_pairs(geom, n, offset, seed):
    """random_pairs with A moved (host arrays, MovedPairs' fields; rigid_moves) by margins spread
    over 1e-7 to 1e-1 of bound_A, and in half the pairs B moved too, by margins spread the same
    over bound_B (B's frame then moves under A)."""
    rng = np.random.default_rng(seed)
    bounds = geom.bound.numpy()
    sa, sb, xa, qa, xb, qb = random_pairs(bounds, n, offset, rng)
    margin = bounds[sa] * 10.0 ** rng.uniform(-7.0, -1.0, n)
    margin_b = bounds[sb] * 10.0 ** rng.uniform(-7.0, -1.0, n) * (np.arange(n) % 2 == 1)
    xa_moved, qa_moved = rigid_moves(rng, xa, qa, bounds[sa], margin)
    xb_moved, qb_moved = rigid_moves(rng, xb, qb, bounds[sb], margin_b)
    return dict(sa=sa.astype(np.int32), sb=sb.astype(np.int32), xa=xa, qa=qa, xa_moved=xa_moved, qa_moved=qa_moved,
                xb=xb, qb=qb, xb_moved=xb_moved, qb_moved=qb_moved, margin=margin, margin_b=margin_b)


def launch_counts(kernel, geom, host, keep, features, device):
    """kernel over the pairs `keep` selects (MovedPairs from moved_pairs' arrays) and `features`
    per pair: (counts, the index of the last miss)."""
    mp = MovedPairs()
    for name, dtype in (("sa", wp.int32), ("sb", wp.int32), ("xa", wp.vec3d), ("qa", wp.quatd),
                        ("xa_moved", wp.vec3d), ("qa_moved", wp.quatd), ("xb", wp.vec3d), ("qb", wp.quatd),
                        ("xb_moved", wp.vec3d), ("qb_moved", wp.quatd), ("margin", wp.float64),
                        ("margin_b", wp.float64)):
        setattr(mp, name, wp.array(np.ascontiguousarray(host[name][keep]), dtype=dtype, device=device))
    counts = wp.zeros(7, dtype=wp.int32, device=device)
    missed = wp.full(1, -1, dtype=wp.int32, device=device)
    wp.launch(kernel, (int(keep.sum()), *features), [geom, mp, counts, missed], device=device)
    return [int(c) for c in counts.numpy()], int(missed.numpy()[0])


@pytest.mark.parametrize("offset", [0.0, 1.0e5])
def test_no_edge_pair_let_through_after_the_motion_is_refused_before(device, offset):
    """20,000 pairs, about the origin and 100 km from it: none of the edge pairs the exact pass lets
    through after the motions is refused by the widened test before them. Not vacuous: at random
    orientations over 500 pass only after the motion (over 3,000 in all); of the pairs the plane
    tests refuse at both poses (interior at both) the widened test still refuses most, so their
    widening is not "let everything through"; and where both margins are below 1e-5 of their
    bodies' bounding radii (where the widened test is nearly exact) it lets through at most 1 % more than the
    exact pass at random orientations. The aligned pairs' parallel edges, which a turn of 1e-5 rad
    or more may take out of parallel, are kept wherever it may."""
    geom = pair_test_geometry(device)
    host = moved_pairs(geom, N_PAIRS, np.array([offset, -0.5 * offset, 0.3 * offset]), 17)
    aligned = np.arange(N_PAIRS) % 4 == 0
    bounds = geom.bound.numpy()
    small = (host["margin"] < 1e-5 * bounds[host["sa"]]) & (host["margin_b"] < 1e-5 * bounds[host["sb"]])
    newly_in_all = 0
    for name, keep in (("random orientations", ~aligned), ("aligned", aligned),
                       ("random orientations, margin < 1e-5 bound", ~aligned & small)):
        (after, before, newly, ahead, wrong, planes_refused, planes_widened), at = launch_counts(
            edge_pairs_ahead, geom, host, keep, (MAX_EDGES, MAX_EDGES), device)
        where = (at // MAX_EDGES**2, at // MAX_EDGES % MAX_EDGES, at % MAX_EDGES)
        assert wrong == 0, f"{name}: {wrong} edge pairs passed after the motion, refused before: (pair, ea, eb) = {where}"
        assert after > 10_000 and planes_refused > 10_000 and planes_widened < 0.5 * planes_refused, (
            name, after, planes_refused, planes_widened)
        if name == "random orientations":
            assert newly > 500, newly
        if name.endswith("bound"):
            assert ahead <= 1.01 * after, (name, after, ahead)
        else:
            newly_in_all += newly
    assert newly_in_all > 3000, newly_in_all


@wp.kernel
def listing_misses(geom: ShapeGeometry, bodies: ck.Bodies, pairs: ck.PairList, work: EdgeWork, listing: EdgeListing,
                   counts: wp.array(dtype=wp.int32)):
    """Per item of the last listing and candidate edge eb < EDGE_BITS of B: counts [0] the exact
    pass lets the pair through at this step's pose, [1] of those, the listing kept no bit for it
    (a miss)."""
    i, eb = wp.tid()
    if i >= work.n[0] or eb >= wp.min(EDGE_BITS, geom.edge_count[ck.pair_pose(bodies, pairs, work.slot[i]).sb]):
        return
    slot = work.slot[i]
    mask = wp.uint64(1) << wp.uint64(eb)
    if (listing.near_b[slot] & mask) == wp.uint64(0):
        return
    it = posed_edge_item(geom, ck.pair_pose(bodies, pairs, slot), slot, work.edge[i])
    eh = b_edge_hit(geom, it, eb)
    kept = (work.may_cross[i] & mask) != wp.uint64(0)
    if eh.valid != 0 and planes_allow(geom, it, eh):
        wp.atomic_add(counts, 0, 1)
        if not kept:
            wp.atomic_add(counts, 1, 1)


def test_the_listing_keeps_every_pair_the_planes_pass_lets_through(device, landed_pour):
    """200 steps of the landed pour (impacts, sliding, listings and rebuilds), list margin 3 mm:
    at every step, each edge pair that the exact planes pass lets through at that step's pose is
    one the last listing kept as a crossing pair (its may_cross bit), though the listing's plane
    tests (planes_widened, for each body's half list margin) dropped pairs. Not vacuous: the
    lists are made again within the run, and at the settled pile's poses the listing keeps 25 %
    fewer crossing pairs with the plane tests than without (docs/model-notes.md)."""
    arrays, scalars = landed_pour(device)
    sim = falling_pour(device, list_margin=3e-3)
    sim.restore(arrays, scalars)
    c = sim.collision
    lists0 = int(c.lists_made.numpy()[0])
    passed = 0
    for step in range(200):
        sim.step()
        counts = wp.zeros(2, dtype=wp.int32, device=device)
        wp.launch(listing_misses, (c.edge_work.slot.shape[0], EDGE_BITS),
                  [sim.model.geometry, sim.bodies, c.pairs, c.edge_work, c.edge_listing, counts], device=device)
        through, missed = (int(v) for v in counts.numpy())
        assert missed == 0, f"step {step}: {missed} of {through} edge pairs the planes pass lets through were not kept"
        passed += through
    assert passed > 20_000 and int(c.lists_made.numpy()[0]) - lists0 >= 2, (passed, c.lists_made.numpy())


@wp.kernel
def vertex_listing_misses(geom: ShapeGeometry, bodies: ck.Bodies, pairs: ck.PairList, touching: ck.SlotList,
                          hist: ck.History, counts: wp.array(dtype=wp.int32)):
    """Per pair the cull kept and vertex feature k (both sides): counts [0] the vertex lies within
    the gap of the other body (it touches: vertex_vs_polyhedron), [1] of those, the list holds no
    entry for it (a miss)."""
    i, k = wp.tid()
    if i >= touching.n[0]:
        return
    slot = touching.slot[i]
    p = ck.pair_pose(bodies, pairs, slot)
    if k >= geom.vert_count[p.sa] + geom.vert_count[p.sb]:
        return
    v = ck.vertex_side(geom, p, k)
    gap = geom.radius[v.sv] + geom.radius[v.sp]
    h = vertex_vs_polyhedron(geom, v.sp, ck.vertex_point(geom, v), feature_tolerance(geom, v.sp), gap)
    if h.sep >= gap:
        return
    wp.atomic_add(counts, 0, 1)
    listed = bool(False)
    for e in range(hist.v_start[slot], hist.v_start[slot] + hist.v_count[slot]):
        if hist.feature[e] == k:
            listed = True
    if not listed:
        wp.atomic_add(counts, 1, 1)


def test_the_listing_keeps_every_vertex_that_touches(device, landed_pour):
    """200 steps of the landed pour, list margin 3 mm: at every step, each vertex within the gap
    of the other body of a pair the cull kept has an entry in the list in force, though the
    listing drops the vertices farther than the gap plus the pair's margin from the other body
    (contact_candidates.far_vertex_bits); over 30,000 touch in the run."""
    arrays, scalars = landed_pour(device)
    sim = falling_pour(device, list_margin=3e-3)
    sim.restore(arrays, scalars)
    c = sim.collision
    touched = 0
    for step in range(200):
        sim.step()
        counts = wp.zeros(2, dtype=wp.int32, device=device)
        wp.launch(vertex_listing_misses, (c.touching.slot.shape[0], 2 * MAX_EDGES),
                  [sim.model.geometry, sim.bodies, c.pairs, c.touching, c.hist[c.parity], counts], device=device)
        touching, missed = (int(v) for v in counts.numpy())
        assert missed == 0, f"step {step}: {missed} of {touching} touching vertices have no entry in the list"
        touched += touching
    assert touched > 30_000, touched
