"""The per-step filters' exact tests in float32, with bounds on float32's rounding (SPEC §7; used by
contact_candidates.planes_pass_kernel and, for the vertex family's plane tests, screen_kernel
(vertex_may_touch32) with CollisionPipeline(filter_precision="float32"); meant for the GPU, where
the filters are on the step's critical path).

The planes pass only filters: every edge pair it lets through is evaluated again in float64 by the
edge force kernel (contact.edge_sub_contact, which starts with the same tests), so a pair let
through that float64 would refuse gets no force. It may therefore run in float32 if it never
refuses a pair that float64 lets through. edge_pair_may_pass evaluates float64's three refusals
(narrow_phase.edge_vs_edge's parallel and interior tests, contact_candidates.planes_allow's plane
tests) in float32 and refuses only where the refusal holds beyond a bound on the difference
between the float32 and the float64 values. u = 2^-24 (float32's unit round-off); float64's own
round-off, about 1e-16 relative, is below every bound taken here.

Bounds on the inputs (B's frame):
- the pair's frame is computed in float64 and rounded (PairFrame32). A vector v rotated in float32
  by the rounded quaternion lies within VEC_U |v| of the float64 rotation: rounding v and the
  quaternion adds 1 u and about 4 u (the rotation is quadratic in q), Warp's quat_rotate about
  25 u more (terms of size |v|, 2|v|, 2|v|, four operations deep); about 32 u, taken as 48 u;
- a point of A's edge, R_ab v + t_ab, within VEC_U bound_A + 3 u (|t_ab| + bound_A) (t_ab's
  rounding and the sum's), A's edge vector d1 within VEC_U |d1|; B's edge (its own frame) within
  u bound_B and u |d2| (float32 copies of ShapeGeometry.edge_origin and edge_delta).

edge_vs_edge's terms (edge_terms32): with L1 = |d1|, L2 = |d2|, Lr = |r|, r = a0 - b0 and e_x the
bound of x, a dot product x·y moves by at most |x| e_y + |y| e_x + 3 u |x||y| (its own rounding);
den = aa ee - bb², s = bb ff - cc ee and t = aa ff - bb cc by the same rule, a product |x| E_y +
|y| E_x. These first-order bounds are doubled (the second-order terms, of relative size (48 u)²,
and the bounds' own rounding) and 16 u of each term's size (den: aa ee; s: L1 L2² Lr; t: L1² L2 Lr)
is added.
- parallel: float64 refuses when den <= 1e-10 aa ee. den = |d1 × d2|² exactly, and the cross
  product's error is that of its vectors, L1 e2 + L2 e1 + 4 u L1 L2 (den's difference of nearly
  equal terms would lose everything), so the pair is surely parallel when |d1 × d2| + its bound <=
  PARALLEL (L1 - e1)(L2 - e2), PARALLEL = sqrt(1e-10) less float64's round-off of den: exactly
  parallel edges (refused by float64, kept by the listing) are refused here too;
- interior: float64 refuses when s <= 1e-9 den or s >= den (1 - 1e-9), likewise t; since den > 0
  wherever float64 gets that far, s + E_s <= 0 or s - E_s >= den + E_den refuses surely.

The plane tests (planes_allow), once the pair is interior: the closest points' parameters s/den,
t/den within (E_s + |s/den| E_den) / (den - E_den) + 2 u |s/den| (nothing is refused where
den <= E_den); the points a0 + (s/den) d1 within e_a0 + E_s' L1 + |s/den| e1 + 2 u (|a0| + |s/den| L1)
(a parameter may pass an end of its edge by its error, so a point lies as far as |s/den| L1
along); B's point taken into A's frame by VEC_U of its length and 3 u of |t_ba| and its length
more; a plane distance n·p - o within p's bound + 5 u (|p| + bound) (the float32 plane's
rounding, |o| <= bound, and the dot product's). A pair is refused only when B's point is surely
more than the gap beyond one of A's planes and A's point surely beyond one of B's (the edges have
not passed through each other).

The screen's plane tests (vertex_may_touch32): the vertex in P's frame within VEC_U |v| + 3 u (|t_vp| +
|v|) (|v| <= bound_V, float32 copies of the vertices, ShapeGeometry.vert32), its distance from P's
centre within that and 2 u of itself, each plane distance as above: an entry is dropped only
where float64 surely drops it (the vertex surely out of reach or surely more than the gap beyond a
plane).

tests/test_planes_float32.py measures each bound against float64 and checks that no pair float64
lets through is refused."""
import warp as wp

from .contact import PairPose, VertexSide
from .geometry import ShapeGeometry

wp.set_module_options({"enable_backward": False})

U32 = wp.constant(wp.float32(2.0**-24))  # float32's unit round-off
VEC_U = wp.constant(wp.float32(48.0 * 2.0**-24))  # rotation error per unit length (module doc)
PARALLEL = wp.constant(wp.float32(0.99999e-5))  # sqrt(1e-10) less float64's round-off of den
Z32 = wp.constant(wp.float32(0.0))
ONE32 = wp.constant(wp.float32(1.0))
TWO32 = wp.constant(wp.float32(2.0))


@wp.struct
class PairFrame32:
    """A pair's frames (contact.PairFrames, computed in float64) rounded to float32, with the
    sizes the error bounds take [m]: p_B = R_ab p_A + t_ab, p_A = R_ba p_B + t_ba."""

    R_ab: wp.quatf
    t_ab: wp.vec3f
    R_ba: wp.quatf
    t_ba: wp.vec3f
    bound_a: wp.float32  # bounding radii of A and B about their centres
    bound_b: wp.float32
    reach_a: wp.float32  # |t_ab| + bound_a: how far A's points lie from B's centre, at most
    e_a: wp.float32  # bound on the error of a point of A in B's frame: VEC_U bound_a + 3 u reach_a
    gap: wp.float32  # r_A + r_B


@wp.func
def pair_frame32(geom: ShapeGeometry, p: PairPose) -> PairFrame32:
    out = PairFrame32()
    out.R_ab = wp.quatf(p.fr.R_ab)
    out.t_ab = wp.vec3f(p.fr.t_ab)
    out.R_ba = wp.quatf(p.fr.R_ba)
    out.t_ba = wp.vec3f(p.fr.t_ba)
    out.bound_a = wp.float32(geom.bound[p.sa])
    out.bound_b = wp.float32(geom.bound[p.sb])
    out.reach_a = wp.length(out.t_ab) + out.bound_a
    out.e_a = VEC_U * out.bound_a + wp.float32(3.0) * U32 * out.reach_a
    out.gap = wp.float32(geom.radius[p.sa] + geom.radius[p.sb])
    return out


@wp.struct
class EdgeTerms32:
    """edge_vs_edge's terms of one edge pair in float32 and bounds on their error (module doc);
    `parallel` is 1 where float64 surely finds the pair parallel."""

    den: wp.float32
    s: wp.float32
    t: wp.float32
    e_den: wp.float32
    e_s: wp.float32
    e_t: wp.float32
    l1: wp.float32  # |d1|, |d2| [m]
    l2: wp.float32
    parallel: int


@wp.func
def edge_terms32(a0: wp.vec3f, d1: wp.vec3f, b0: wp.vec3f, d2: wp.vec3f, e_a0: wp.float32, e1: wp.float32,
                 e_b0: wp.float32, e2: wp.float32) -> EdgeTerms32:
    """Terms of segments a0 + s d1 and b0 + t d2, their inputs within e_a0, e1, e_b0, e2 of float64's."""
    out = EdgeTerms32()
    r = a0 - b0
    aa = wp.dot(d1, d1)
    ee = wp.dot(d2, d2)
    bb = wp.dot(d1, d2)
    cc = wp.dot(d1, r)
    ff = wp.dot(d2, r)
    l1 = wp.sqrt(aa)
    l2 = wp.sqrt(ee)
    lr = wp.length(r)
    er = e_a0 + e_b0 + U32 * lr
    u3 = wp.float32(3.0) * U32
    E_aa = TWO32 * l1 * e1 + u3 * aa
    E_ee = TWO32 * l2 * e2 + u3 * ee
    E_bb = l1 * e2 + l2 * e1 + u3 * l1 * l2
    E_cc = l1 * er + lr * e1 + u3 * l1 * lr
    E_ff = l2 * er + lr * e2 + u3 * l2 * lr
    abb = wp.abs(bb)
    acc = wp.abs(cc)
    aff = wp.abs(ff)
    out.den = aa * ee - bb * bb
    out.s = bb * ff - cc * ee
    out.t = aa * ff - bb * cc
    u16 = wp.float32(16.0) * U32
    out.e_den = TWO32 * (ee * E_aa + aa * E_ee + TWO32 * abb * E_bb + u3 * (aa * ee + bb * bb)) + u16 * aa * ee
    out.e_s = (TWO32 * (abb * E_ff + aff * E_bb + acc * E_ee + ee * E_cc + u3 * (abb * aff + acc * ee))
               + u16 * l1 * ee * lr)
    out.e_t = (TWO32 * (aa * E_ff + aff * E_aa + abb * E_cc + acc * E_bb + u3 * (aa * aff + abb * acc))
               + u16 * aa * l2 * lr)
    out.l1 = l1
    out.l2 = l2
    c = wp.cross(d1, d2)
    lc = wp.length(c)
    e_c = l1 * e2 + l2 * e1 + wp.float32(4.0) * U32 * l1 * l2 + TWO32 * U32 * lc
    out.parallel = int(lc + e_c <= PARALLEL * (l1 - e1 - TWO32 * U32 * l1) * (l2 - e2 - TWO32 * U32 * l2))
    return out


@wp.func
def surely_outside(t: EdgeTerms32) -> bool:
    """float64's interior test surely fails: a closest point's parameter surely <= 0 or >= 1."""
    lo = t.s + t.e_s <= Z32 or t.t + t.e_t <= Z32
    hi = t.s - t.e_s >= t.den + t.e_den or t.t - t.e_t >= t.den + t.e_den
    return lo or hi


@wp.func
def parameter_error(num: wp.float32, e_num: wp.float32, t: EdgeTerms32) -> wp.float32:
    """Bound on the error of num / den (den > e_den)."""
    q = wp.abs(num / t.den)
    return (e_num + q * t.e_den) / (t.den - t.e_den) + TWO32 * U32 * q


@wp.func
def beyond_a_plane32(geom: ShapeGeometry, shape: int, p: wp.vec3f, margin: wp.float32) -> bool:
    """p (shape's frame) lies more than margin outside some face plane of the shape (float32 planes)."""
    f0 = geom.face_start[shape]
    for f in range(geom.face_count[shape]):
        pl = geom.face_plane32[f0 + f]
        if pl[0] * p[0] + pl[1] * p[1] + pl[2] * p[2] - pl[3] > margin:
            return True
    return False


@wp.func
def edge_pair_may_pass(geom: ShapeGeometry, sa: int, sb: int, f: PairFrame32, ea: int, eb: int) -> bool:
    """False only where float64's edge_vs_edge or planes_allow surely refuses edge ea of A against
    edge eb of B at this pose (module doc)."""
    ka = geom.edge_start[sa] + ea
    kb = geom.edge_start[sb] + eb
    a0 = wp.quat_rotate(f.R_ab, geom.edge_origin32[ka]) + f.t_ab
    d1 = wp.quat_rotate(f.R_ab, geom.edge_delta32[ka])
    b0 = geom.edge_origin32[kb]
    d2 = geom.edge_delta32[kb]
    e1 = VEC_U * wp.length(d1)
    e2 = U32 * wp.length(d2)
    e_b0 = U32 * f.bound_b
    t = edge_terms32(a0, d1, b0, d2, f.e_a, e1, e_b0, e2)
    if t.parallel != 0 or surely_outside(t):
        return False
    if t.den <= t.e_den:
        return True
    sp = t.s / t.den
    tp = t.t / t.den
    asp = wp.abs(sp)
    atp = wp.abs(tp)
    u2 = TWO32 * U32
    u5 = wp.float32(5.0) * U32
    pa = a0 + sp * d1
    e_pa = f.e_a + parameter_error(t.s, t.e_s, t) * t.l1 + asp * e1 + u2 * (f.reach_a + asp * t.l1)
    pb = b0 + tp * d2
    len_pb = f.bound_b + atp * t.l2
    e_pb = e_b0 + parameter_error(t.t, t.e_t, t) * t.l2 + atp * e2 + u2 * len_pb
    p = wp.quat_rotate(f.R_ba, pb) + f.t_ba  # A's frame
    len_p = len_pb + wp.length(f.t_ba)
    e_p = e_pb + VEC_U * len_pb + wp.float32(3.0) * U32 * len_p
    if beyond_a_plane32(geom, sa, p, f.gap * (ONE32 + U32) + e_p + u5 * (len_p + f.bound_a)):
        len_pa = f.reach_a + asp * t.l1
        return not beyond_a_plane32(geom, sb, pa, e_pa + u5 * (len_pa + f.bound_b))
    return True


@wp.func
def vertex_may_touch32(geom: ShapeGeometry, v: VertexSide, gap: wp.float64) -> bool:
    """False only where float64 surely finds the vertex of V farther than the gap beyond P's
    bounding reach (narrow_phase.bounding_reach) or beyond one of P's face planes (module doc)."""
    R = wp.quatf(v.R_vp)
    t = wp.vec3f(v.t_vp)
    q = wp.quat_rotate(R, geom.vert32[geom.vert_start[v.sv] + v.kv]) + t
    bound_v = wp.float32(geom.bound[v.sv])
    bound_p = wp.float32(geom.bound[v.sp])
    len_q = wp.length(q)
    e_q = VEC_U * bound_v + wp.float32(3.0) * U32 * (wp.length(t) + bound_v)
    reach = wp.float32(geom.bound[v.sp] - geom.radius[v.sp] + gap)
    if len_q - e_q - TWO32 * U32 * len_q > reach * (ONE32 + TWO32 * U32):
        return False
    g32 = wp.float32(gap)
    return not beyond_a_plane32(geom, v.sp, q, g32 * (ONE32 + U32) + e_q + wp.float32(5.0) * U32 * (len_q + bound_p))
