"""The edge pairs each step's count tests are listed with the sub-contact list
(contact_candidates.list_may_cross) by narrow_phase.edges_may_cross: a pair of edges that
edge_vs_edge finds crossing after a rigid motion of A's edge, of at most `shift` at each point and
`turn` in direction, was accepted by edges_may_cross before it. Checked
on random pairs placed about the edge of the crossing region, near-parallel ones included,
against the exact test of the moved pair (float64, the same code the per-step planes pass runs)."""
import numpy as np
import warp as wp
from scipy.spatial.transform import Rotation

from dpdem_warp.kernels.narrow_phase import edge_vs_edge, edges_may_cross

N = 40_000


@wp.kernel
def classify(a0: wp.array(dtype=wp.vec3d), d1: wp.array(dtype=wp.vec3d), b0: wp.array(dtype=wp.vec3d),
             d2: wp.array(dtype=wp.vec3d), a0_moved: wp.array(dtype=wp.vec3d), d1_moved: wp.array(dtype=wp.vec3d),
             shift: wp.array(dtype=wp.float64), turn: wp.array(dtype=wp.float64), out: wp.array(dtype=wp.vec3i)):
    """Per pair: (listed: edges_may_cross before the motion, crossing before, crossing after)."""
    i = wp.tid()
    listed = wp.where(edges_may_cross(a0[i], d1[i], b0[i], d2[i], shift[i], turn[i]), 1, 0)
    out[i] = wp.vec3i(listed, edge_vs_edge(a0[i], d1[i], b0[i], d2[i]).valid,
                      edge_vs_edge(a0_moved[i], d1_moved[i], b0[i], d2[i]).valid)


def unit_rows(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def random_pairs(rng, n):
    """B's edge from b0 by d2; A's edge through the point at parameter s0 of its own line, which
    passes at t0 along B's line, h off it along the common normal; s0, t0 spread about [0, 1]
    (the boundary of the crossing region), a fifth of the pairs within 2° of parallel."""
    l2 = rng.uniform(0.01, 0.3, n)
    d2 = unit_rows(rng, n) * l2[:, None]
    b0 = rng.uniform(-0.2, 0.2, (n, 3))
    u1 = unit_rows(rng, n)
    near = rng.random(n) < 0.2
    tilt = np.radians(rng.uniform(0.0, 2.0, n))
    side = unit_rows(rng, n)
    side -= (side * d2).sum(1, keepdims=True) * d2 / l2[:, None] ** 2
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    u_par = np.cos(tilt)[:, None] * d2 / l2[:, None] + np.sin(tilt)[:, None] * side
    u1[near] = u_par[near]
    l1 = rng.uniform(0.01, 0.3, n)
    d1 = u1 * l1[:, None]
    normal = np.cross(d1, d2)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    s0 = rng.uniform(-0.15, 1.15, n)
    t0 = rng.uniform(-0.15, 1.15, n)
    h = rng.uniform(-0.03, 0.03, n)
    a0 = b0 + t0[:, None] * d2 + h[:, None] * normal - s0[:, None] * d1
    return a0, d1, b0, d2


def rigid_motions(rng, a0, d1):
    """A rotation about a point near the edge (a third of them about its midpoint), then a
    translation; `shift` and `turn` are exactly what the motion used (the most any point of the
    edge moved, at an end, and the angle), so the test allows no slack beyond edges_may_cross's."""
    n = len(a0)
    angle = 10.0 ** rng.uniform(-6.0, -1.3, n)
    rot = Rotation.from_rotvec(unit_rows(rng, n) * angle[:, None])
    l1 = np.linalg.norm(d1, axis=1)
    offset = rng.uniform(0.0, 2.0, n) * (rng.random(n) > 1 / 3)
    centre = a0 + 0.5 * d1 + unit_rows(rng, n) * (offset * l1)[:, None]
    step = unit_rows(rng, n) * (10.0 ** rng.uniform(-5.0, -2.0, n) * (rng.random(n) > 0.25))[:, None]
    a0_moved = rot.apply(a0 - centre) + centre + step
    d1_moved = rot.apply(d1)
    shift = np.maximum(np.linalg.norm(a0_moved - a0, axis=1), np.linalg.norm(a0_moved + d1_moved - a0 - d1, axis=1))
    return a0_moved, d1_moved, shift, angle


def run(a0, d1, b0, d2, a0_moved, d1_moved, shift, turn):
    vec = lambda v: wp.array(v, dtype=wp.vec3d, device="cpu")
    out = wp.zeros(len(a0), dtype=wp.vec3i, device="cpu")
    wp.launch(classify, len(a0), [vec(a0), vec(d1), vec(b0), vec(d2), vec(a0_moved), vec(d1_moved),
                                  wp.array(shift, dtype=wp.float64, device="cpu"),
                                  wp.array(turn, dtype=wp.float64, device="cpu"), out], device="cpu")
    listed, before, after = out.numpy().T.astype(bool)
    return listed, before, after


def test_pairs_that_cross_after_a_bounded_motion_were_listed():
    rng = np.random.default_rng(7)
    a0, d1, b0, d2 = random_pairs(rng, N)
    a0_moved, d1_moved, shift, turn = rigid_motions(rng, a0, d1)
    listed, before, after = run(a0, d1, b0, d2, a0_moved, d1_moved, shift, turn)
    missed = after & ~listed
    assert not missed.any(), f"{missed.sum()} pairs crossed after the motion but were not listed"
    # not vacuous: many pairs only cross after their motion (the widening is what lists them) ...
    assert (after & ~before).sum() > 500
    # ... and the widening still drops most pairs that cross neither before nor after (a test that
    # listed everything would pass the first assertion)
    neither = ~before & ~after
    assert listed[neither].mean() < 0.6, listed[neither].mean()
    print(f"{(after & ~before).sum()} pairs came to cross; listed {listed.mean():.3f} of all, "
          f"{listed[neither].mean():.3f} of those crossing neither before nor after")


def test_without_motion_the_listing_is_the_exact_test():
    """shift = turn = 0: every crossing pair is listed, and pairs clearly outside the crossing
    region (their closest points more than 1e-6 of an edge beyond an end) are not."""
    rng = np.random.default_rng(11)
    a0, d1, b0, d2 = random_pairs(rng, N)
    zero = np.zeros(N)
    listed, before, _ = run(a0, d1, b0, d2, a0, d1, zero, zero)
    assert before.sum() > 5000 and not (before & ~listed).any()
    r = a0 - b0
    aa, ee, bb = (d1 * d1).sum(1), (d2 * d2).sum(1), (d1 * d2).sum(1)
    den = aa * ee - bb * bb
    s = (bb * (d2 * r).sum(1) - (d1 * r).sum(1) * ee) / den
    t = (aa * (d2 * r).sum(1) - bb * (d1 * r).sum(1)) / den
    outside = (np.minimum(s, 1 - s) < -1e-6) | (np.minimum(t, 1 - t) < -1e-6)
    assert outside.sum() > 5000 and not listed[outside].any()
