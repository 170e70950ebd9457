"""The filters widened for a pose known within a bound (kernels/filters_ahead.py): an edge pair
the exact planes pass lets through (edge_vs_edge and planes_allow), or a vertex entry the exact
screen keeps (bounding reach, face planes), after a rigid motion of A within the margin its test
was given, was let through by the widened test at the pose before the motion. Random pairs of
five shapes from deep overlap to just apart (a quarter with exactly parallel edges), A moved by
margins from 1e-7 to 1e-1 of its bounding radius; the margin is exactly what the motion used, so
the test allows no slack beyond the widened tests' own."""
import os
import sys

import numpy as np
import pytest
import warp as wp
from scipy.spatial.transform import Rotation

from dpdem_warp.kernels import contact as ck
from dpdem_warp.kernels.contact_candidates import b_edge_hit, planes_allow, posed_edge_item
from dpdem_warp.kernels.filters_ahead import edge_pair_may_pass_within, pair_motion, predicted_pose, vertex_may_touch
from dpdem_warp.kernels.geometry import ShapeGeometry
from dpdem_warp.kernels.narrow_phase import beyond_a_plane, bounding_reach

sys.path.insert(0, os.path.dirname(__file__))
from dem_scenes import free_body  # noqa: E402
from pair_samples import MAX_EDGES, pair_test_geometry, random_pairs, unit  # noqa: E402

N_PAIRS = 20_000
F64 = wp.float64


@wp.struct
class MovedPairs:
    """Pairs before and after A's motion (B fixed), and the margin of each motion [m]."""

    sa: wp.array(dtype=wp.int32)
    sb: wp.array(dtype=wp.int32)
    xa: wp.array(dtype=wp.vec3d)
    qa: wp.array(dtype=wp.quatd)
    xa_moved: wp.array(dtype=wp.vec3d)
    qa_moved: wp.array(dtype=wp.quatd)
    xb: wp.array(dtype=wp.vec3d)
    qb: wp.array(dtype=wp.quatd)
    margin: wp.array(dtype=wp.float64)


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
    after = exact_edge_pass(geom, ck.pose_of(a, b, mp.xa_moved[i], mp.qa_moved[i], mp.xb[i], mp.qb[i]), ea, eb)
    before = exact_edge_pass(geom, p, ea, eb)
    m = pair_motion(geom, a, b, wp.length(p.fr.t_ab), mp.margin[i], F64(0.0))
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


@wp.func
def exact_vertex_keep(geom: ShapeGeometry, v: ck.VertexSide) -> bool:
    q = ck.vertex_point(geom, v)
    gap = geom.radius[v.sv] + geom.radius[v.sp]
    return not (wp.length(q) > bounding_reach(geom, v.sp, gap) or beyond_a_plane(geom, v.sp, q, gap))


@wp.kernel
def vertices_ahead(geom: ShapeGeometry, mp: MovedPairs, counts: wp.array(dtype=wp.int32),
                   missed: wp.array(dtype=wp.int32)):
    """Vertex entry k (k < V_A + V_B) of pair i; counts as edge_pairs_ahead's [0]-[4]."""
    i, k = wp.tid()
    a = mp.sa[i]
    b = mp.sb[i]
    if k >= geom.vert_count[a] + geom.vert_count[b]:
        return
    p = ck.pose_of(a, b, mp.xa[i], mp.qa[i], mp.xb[i], mp.qb[i])
    v = ck.vertex_side(geom, p, k)
    after = exact_vertex_keep(geom, ck.vertex_side(
        geom, ck.pose_of(a, b, mp.xa_moved[i], mp.qa_moved[i], mp.xb[i], mp.qb[i]), k))
    before = exact_vertex_keep(geom, v)
    apart = wp.length(p.fr.t_ab)
    m = pair_motion(geom, a, b, apart, mp.margin[i], F64(0.0))  # the vertex is A's
    if v.on_a == 0:
        m = pair_motion(geom, b, a, apart, F64(0.0), mp.margin[i])
    gap = geom.radius[v.sv] + geom.radius[v.sp]
    ahead = vertex_may_touch(geom, v.sp, ck.vertex_point(geom, v), gap, m.shift)
    count(counts, 0, after)
    count(counts, 1, before)
    count(counts, 2, after and not before)
    count(counts, 3, ahead)
    if after and not ahead:
        wp.atomic_add(counts, 4, 1)
        missed[0] = i * 2 * MAX_EDGES + k


def moved_pairs(geom, n, offset, seed):
    """random_pairs with A moved (host arrays, MovedPairs' fields): a translation and a rotation
    about its centre, of margin |translation| + bound_A × angle spread over 1e-7 to 1e-1 of bound_A
    (a fifth only rotated)."""
    rng = np.random.default_rng(seed)
    bounds = geom.bound.numpy()
    sa, sb, xa, qa, xb, qb = random_pairs(bounds, n, offset, rng)
    margin = bounds[sa] * 10.0 ** rng.uniform(-7.0, -1.0, n)
    turned = rng.uniform(0.0, 1.0, n) * margin  # of the margin, the rotation's share
    turned[np.arange(n) % 5 == 2] = margin[np.arange(n) % 5 == 2]
    xa_moved = xa + unit(rng, n) * (margin - turned)[:, None]
    qa_moved = (Rotation.from_rotvec(unit(rng, n) * (turned / bounds[sa])[:, None]) * Rotation.from_quat(qa)).as_quat()
    return dict(sa=sa.astype(np.int32), sb=sb.astype(np.int32), xa=xa, qa=qa, xa_moved=xa_moved, qa_moved=qa_moved,
                xb=xb, qb=qb, margin=margin)


def launch_counts(kernel, geom, host, keep, features, device):
    """kernel over the pairs `keep` selects (MovedPairs from moved_pairs' arrays) and `features`
    per pair: (counts, the index of the last miss)."""
    mp = MovedPairs()
    for name, dtype in (("sa", wp.int32), ("sb", wp.int32), ("xa", wp.vec3d), ("qa", wp.quatd),
                        ("xa_moved", wp.vec3d), ("qa_moved", wp.quatd), ("xb", wp.vec3d), ("qb", wp.quatd),
                        ("margin", wp.float64)):
        setattr(mp, name, wp.array(np.ascontiguousarray(host[name][keep]), dtype=dtype, device=device))
    counts = wp.zeros(7, dtype=wp.int32, device=device)
    missed = wp.full(1, -1, dtype=wp.int32, device=device)
    wp.launch(kernel, (int(keep.sum()), *features), [geom, mp, counts, missed], device=device)
    return [int(c) for c in counts.numpy()], int(missed.numpy()[0])


@pytest.mark.parametrize("offset", [0.0, 1.0e5])
def test_no_edge_pair_let_through_after_the_motion_is_refused_before(device, offset):
    """20,000 pairs, about the origin and 100 km from it: none of the edge pairs the exact pass lets
    through after A's motion is refused by the widened test before it. Not vacuous: at random
    orientations over 500 pass only after the motion (over 3,000 in all); of the pairs the plane
    tests refuse at both poses (interior at both) the widened test still refuses most, so their
    widening is not "let everything through"; and where the margin is below 1e-5 of A's bounding
    radius (a step's prediction error is far below that) it lets through at most 1 % more than the
    exact pass at random orientations. The aligned pairs' parallel edges, which a turn of 1e-5 rad
    or more may take out of parallel, are kept wherever it may."""
    geom = pair_test_geometry(device)
    host = moved_pairs(geom, N_PAIRS, np.array([offset, -0.5 * offset, 0.3 * offset]), 17)
    aligned = np.arange(N_PAIRS) % 4 == 0
    small = host["margin"] < 1e-5 * geom.bound.numpy()[host["sa"]]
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


@pytest.mark.parametrize("offset", [0.0, 1.0e5])
def test_no_vertex_entry_kept_after_the_motion_is_dropped_before(device, offset):
    """Every vertex entry (both sides) of the 20,000 moved pairs: none the exact screen keeps after
    A's motion is dropped by the widened test before it; over 100 are kept only after the motion,
    and where the margin is below 1e-5 of A's bounding radius the widened test keeps at most 1 %
    more than the exact one."""
    geom = pair_test_geometry(device)
    host = moved_pairs(geom, N_PAIRS, np.array([offset, 0.3 * offset, -offset]), 19)
    small = host["margin"] < 1e-5 * geom.bound.numpy()[host["sa"]]
    for name, keep in (("all", np.ones(N_PAIRS, bool)), ("margin < 1e-5 bound", small)):
        counts, at = launch_counts(vertices_ahead, geom, host, keep, (2 * MAX_EDGES,), device)
        after, before, newly, ahead, wrong = counts[:5]
        assert wrong == 0, f"{name}: {wrong} vertex entries kept after the motion, dropped before: (pair, k) = {divmod(at, 2 * MAX_EDGES)}"
        assert after > 10_000, (name, after)
        if name == "all":
            assert newly > 100, newly
        else:
            assert ahead <= 1.01 * after, (name, after, ahead)


@wp.kernel
def predict(x: wp.array(dtype=wp.vec3d), q: wp.array(dtype=wp.quatd), v: wp.array(dtype=wp.vec3d),
            w: wp.array(dtype=wp.vec3d), dt: wp.float64, out: wp.array(dtype=wp.transformd)):
    i = wp.tid()
    out[i] = predicted_pose(x[i], q[i], v[i], w[i], dt)


def prediction_error(device, size, dt, gravity=(0.0, 0.0, 0.0)):
    """One step of a lone box (velocity (0.3, -0.2, 0.1) m/s, body-frame ω (0.6, 0.3, 2.0) rad/s):
    (x' - x_pred [m], the angle between q' and q_pred [rad], |ω| [rad/s], the body's inertia)."""
    model, state, sim = free_body(device, size, (0.6, 0.3, 2.0), dt, gravity=gravity, velocity=(0.3, -0.2, 0.1))
    out = wp.zeros(1, dtype=wp.transformd, device=device)
    wp.launch(predict, 1, [state.x, state.q, state.v, state.w, wp.float64(dt), out], device=device)
    pred = out.numpy()[0]
    w = np.linalg.norm(state.w.numpy()[0])
    sim.step()
    angle = (Rotation.from_quat(state.q.numpy()[0]) * Rotation.from_quat(pred[3:]).inv()).magnitude()
    return state.x.numpy()[0] - pred[:3], angle, w, model.inertia_host[0]


def test_the_prediction_misses_by_the_steps_acceleration(device):
    """The filters' predicted pose against the integrator's step: under gravity alone a body lands
    g dt² from x + v dt (semi-implicit Euler: x' = x + (v + g dt) dt); a cube (isotropic inertia)
    turns by ω dt but for the splitting's third-order error (integration.free_rotation: rotations
    about the body axes in turn), below (|ω| dt)³; a plate's ω precesses, and the prediction misses by about ½|dω/dt| dt²
    (|dω/dt| at most the largest |I_i - I_j|/I_k times |ω|²): second order, a quarter at half the
    step. So a margin that bounds |a| dt² plus the bound times ½|dω/dt| dt² covers the step."""
    dt, g = 2.0e-3, np.array([0.0, 0.0, -9.81])
    dx, angle, w, _ = prediction_error(device, (1.0, 1.0, 1.0), dt, gravity=tuple(g))
    assert np.abs(dx - g * dt**2).max() < 1e-12, (dx, g * dt**2)
    assert angle < (w * dt) ** 3, (angle, (w * dt) ** 3)
    errors = []
    for h in (dt, dt / 2):
        dx, angle, w, inertia = prediction_error(device, (1.0, 1.4, 0.3), h)
        assert np.abs(dx).max() < 1e-15
        i1, i2, i3 = inertia
        ratio = max(abs(i2 - i3) / i1, abs(i3 - i1) / i2, abs(i1 - i2) / i3)
        assert 0.05 * ratio * w**2 * h**2 < angle <= 0.5 * ratio * w**2 * h**2, (angle, ratio * w**2 * h**2)
        errors.append(angle)
    assert 3.6 < errors[0] / errors[1] < 4.4, errors
