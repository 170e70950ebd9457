"""The planes pass's tests (edge_vs_edge and contact_candidates.planes_allow) widened for a pose
known only within a bound: edge_pair_may_pass_within returns False only where the exact tests
refuse the edge pair at every pose of A within the motion. The listing keeps as crossing pairs
only the edge pairs that pass it for the list's whole life (contact_candidates.may_cross_bits),
so the per-step planes pass tests fewer pairs and lists the same entries (docs/model-notes.md,
thirtieth session).

A motion is given in B's frame (PairMotion): each point of A's edge moves by at most `shift` [m],
A turns by at most `turn` [rad], and each body's points within its bounding radius move by at
most its own margin (COM offset + bound × rotation angle), from which plane_motion_at bounds how
far A's face planes move at a point of B. pair_motion makes one from the two margins."""
import warp as wp

from .contact import PairPose
from .geometry import F0, F1, HALF, ShapeGeometry
from .narrow_phase import PARALLEL_SIN2, beyond_a_plane, crossing_bounds, may_cross

ROUNDING = 1.0e-12  # relative round-off allowance of a plane distance, of the coordinates' size
# sin² below which two edges stay parallel at every pose (edge_vs_edge refuses them): PARALLEL_SIN2,
# less 1e-13 (the round-off of den, a few 1e-16 |d1|²|d2|², a thousand times over)
STILL_PARALLEL = PARALLEL_SIN2 * (1.0 - 1.0e-3)


@wp.struct
class PairMotion:
    """A bound on A's motion in B's frame (module docstring)."""

    shift: wp.float64  # [m] at each point of A's edge (or of what `reach` covers: pair_motion)
    turn: wp.float64  # [rad]
    margin_a: wp.float64  # [m] A's own motion at each point within its bounding radius (world)
    margin_b: wp.float64  # [m] B's own motion at each point within its bounding radius (world)


@wp.func
def pair_motion(geom: ShapeGeometry, sa: int, sb: int, reach: wp.float64, margin_a: wp.float64,
                margin_b: wp.float64) -> PairMotion:
    """A's motion in B's frame (shapes sa, sb) when each body's points within its bounding radius
    move by at most its margin [m] (COM offset + bound × rotation angle <= margin): A turns by at
    most margin_a/bound_a + margin_b/bound_b, and B's frame moves a point at distance ρ from B's
    centre by at most max(1, ρ/bound_b) margin_b; `shift` covers A's points up to `reach` [m] from
    B's centre (the farther end of an edge, or |t_ab| + bound_a for all of A)."""
    bb = geom.bound[sb]
    out = PairMotion()
    out.shift = margin_a + wp.max(F1, reach / bb) * margin_b
    out.turn = margin_a / geom.bound[sa] + margin_b / bb
    out.margin_a = margin_a
    out.margin_b = margin_b
    return out


@wp.func
def plane_motion_at(geom: ShapeGeometry, p: PairPose, m: PairMotion, q: wp.vec3d, q_a: wp.vec3d) -> wp.float64:
    """How far A's face planes may move at the point q of B's frame (q_a: the same point in A's
    frame), in B's frame [m]: A's material point there moves by margin_a, plus turn times its
    distance outside A's bounding sphere, and B's frame moves a point at q by max(1, |q|/bound_b)
    margin_b."""
    return (m.margin_a + m.turn * wp.max(wp.length(q_a) - geom.bound[p.sa], F0)
            + wp.max(F1, wp.length(q) / geom.bound[p.sb]) * m.margin_b)


@wp.func
def wholly_beyond_a_plane(geom: ShapeGeometry, shape: int, p0: wp.vec3d, p1: wp.vec3d, m0: wp.float64,
                          m1: wp.float64) -> bool:
    """Segment p0-p1 (shape's frame) lies beyond one face plane of the shape, p0 by more than m0 and
    p1 by more than m1 [m] (so every point of it by more than the smaller)."""
    f0 = geom.face_start[shape]
    for f in range(geom.face_count[shape]):
        n = geom.face_normal[f0 + f]
        d = geom.face_offset[f0 + f]
        if wp.dot(n, p0) - d > m0 and wp.dot(n, p1) - d > m1:
            return True
    return False


@wp.func
def segments_apart(geom: ShapeGeometry, p: PairPose, a0: wp.vec3d, d: wp.vec3d, b0: wp.vec3d, d2: wp.vec3d,
                   m: PairMotion, gap: wp.float64, slack: wp.float64) -> bool:
    """planes_allow refuses every point pair of the two edges at every pose within m: B's edge
    lies wholly more than the gap beyond a face plane of A (each end widened by how far A's plane
    moves there) and A's edge wholly beyond a face plane of B (widened by shift), both by `slack`
    more [m]."""
    R = p.fr.R_ba
    q0 = wp.quat_rotate(R, b0) + p.fr.t_ba
    q1 = wp.quat_rotate(R, b0 + d2) + p.fr.t_ba
    m0 = gap + plane_motion_at(geom, p, m, b0, q0)
    m1 = gap + plane_motion_at(geom, p, m, b0 + d2, q1)
    if not wholly_beyond_a_plane(geom, p.sa, q0, q1, m0, m1):
        return False
    out = m.shift + slack
    return wholly_beyond_a_plane(geom, p.sb, a0, a0 + d, out, out)


@wp.func
def edge_pair_may_pass_within(geom: ShapeGeometry, p: PairPose, a0: wp.vec3d, d: wp.vec3d, eb: int,
                              m: PairMotion) -> bool:
    """False only if edge_vs_edge or planes_allow refuses A's edge (from a0 by d, B's frame, at the
    pair's pose p: contact_candidates.posed_edge_item) and B's edge eb at every pose of A within m
    (B's frame). The interior test is crossing_bounds', and edges that stay parallel (den + dden
    below edge_vs_edge's threshold) are refused as it refuses them. The plane tests are taken at
    the closest points of this pose, s and t along the edges, widened by how far those can move:
    with den' >= den - dden > 0, |s' - s| <= (ds + |s - 1/2| dden) / (den - dden), and at most
    |s - 1/2| + 1/2 as s' lies in [0, 1] (the same for t). A's point pa = a0 + s d moves by at most
    shift (|s| + |1 - s|) + |s' - s| |d|, B's point pb by |t' - t| |d2|; pb's distance to a face
    plane of A changes by that and by how far A's plane moves at pb (plane_motion_at). Where
    den - dden <= 0 (near-parallel edges that the motion may turn out of parallel) the closest
    points are not bounded: the pair is refused only if it is by the plane tests at every point
    of the two edges (segments_apart)."""
    sa = p.sa
    sb = p.sb
    e = geom.edge_start[sb] + eb
    b0 = geom.edge_origin[e]
    d2 = geom.edge_delta[e]
    c = crossing_bounds(a0, d, b0, d2, m.shift, m.turn)
    if not may_cross(c) or c.den + c.dden < wp.float64(STILL_PARALLEL) * wp.dot(d, d) * wp.dot(d2, d2):
        return False
    gap = geom.radius[sa] + geom.radius[sb]
    size = wp.float64(ROUNDING) * (wp.length(p.fr.t_ab) + geom.bound[sa] + geom.bound[sb])
    low = c.den - c.dden
    if low <= F0:
        return not segments_apart(geom, p, a0, d, b0, d2, m, gap + size, size)
    s_off = c.s_m / c.den  # s - 1/2
    t_off = c.t_m / c.den
    s_move = wp.min((c.ds + wp.abs(s_off) * c.dden) / low, wp.abs(s_off) + HALF)
    t_move = wp.min((c.dt + wp.abs(t_off) * c.dden) / low, wp.abs(t_off) + HALF)
    s = HALF + s_off
    pa = a0 + s * d
    pb = b0 + (HALF + t_off) * d2
    pb_a = wp.quat_rotate(p.fr.R_ba, pb) + p.fr.t_ba
    move_a = m.shift * (wp.abs(s) + wp.abs(F1 - s)) + s_move * wp.length(d) + size
    move_b = t_move * wp.length(d2) + plane_motion_at(geom, p, m, pb, pb_a) + size
    if beyond_a_plane(geom, sa, pb_a, gap + move_b):
        return not beyond_a_plane(geom, sb, pa, move_a)
    return True
