"""Hand-over weights of sub-contacts and their gradients over the rigid motions (SPEC §3 and
docs/model-notes.md: a weighted sub-contact's elastic energy is w φ, so its force carries −φ ∇w).

Edge pairs: the weight fades out as the closest points reach an edge end (end margins, analytic
gradient by the product rule). Vertex sub-contacts: the weight is a ramp of the support margin
m = n·d; margin_gradient gives ∂m over the rigid motions of both bodies. Float64, frames as stated.
"""
import warp as wp

from .geometry import F0, F1, ramp, ramp_slope
from .narrow_phase import KIND_EDGE, KIND_FACE

wp.set_module_options({"enable_backward": False})


@wp.struct
class MarginWithGradient:
    """An end margin m and its gradient over the four points it depends on (same frame) [1/m]."""

    value: wp.float64
    dv: wp.vec3d
    du: wp.vec3d
    ds0: wp.vec3d
    ds1: wp.vec3d


@wp.func
def end_margin_gradient(v: wp.vec3d, u: wp.vec3d, s0: wp.vec3d, s1: wp.vec3d) -> MarginWithGradient:
    """End margin of segment end v (other end u) toward segment s, the support margin of v there:
    0 when the point of s closest to v reaches v, where v's own vertex sub-contact takes over.
    m = û·ŵ with U = u − v, W = q − v, q the point of segment s closest to v: dm = gUᵀdU + gWᵀdW,
    gU = (ŵ − m û)/|U|, gW = (û − m ŵ)/|W|; q = s0 + τ e (e = s1 − s0, τ = (v − s0)·e/e·e) moves
    with v, s0 and s1 while τ is inside (0, 1), and is an end of s otherwise."""
    out = MarginWithGradient()
    e = s1 - s0
    inv_ee = F1 / wp.dot(e, e)  # reciprocals, then products (geometry.unit)
    tau = wp.dot(v - s0, e) * inv_ee
    t = wp.clamp(tau, F0, F1)
    U = u - v
    W = s0 + t * e - v
    inv_lu = F1 / wp.length(U)
    inv_lw = F1 / wp.max(wp.length(W), wp.float64(1.0e-300))
    uh = U * inv_lu
    wh = W * inv_lw
    m = wp.dot(uh, wh)
    gu = (wh - m * uh) * inv_lu
    gw = (uh - m * wh) * inv_lw
    zero = wp.vec3d(F0, F0, F0)
    out.value = m
    out.du = gu
    out.dv = -gu - gw
    out.ds0 = zero
    out.ds1 = zero
    if tau <= F0:
        out.ds0 = gw
    elif tau >= F1:
        out.ds1 = gw
    else:
        c = wp.dot(gw, e) * inv_ee
        r = c * (v - s0) - wp.float64(2.0) * c * tau * e
        out.dv = out.dv + c * e
        out.ds0 = (F1 - tau) * gw - c * e - r
        out.ds1 = tau * gw + r
    return out


@wp.struct
class EndWeight:
    """Weight of an edge-edge sub-contact and its gradient over the four segment ends (frame of
    the ends) [1/m]; the gradient is zero where the weight is 0 or 1."""

    value: wp.float64
    a0: wp.vec3d
    a1: wp.vec3d
    b0: wp.vec3d
    b1: wp.vec3d


@wp.func
def edge_end_weight(a0: wp.vec3d, a1: wp.vec3d, b0: wp.vec3d, b1: wp.vec3d, blend: wp.float64) -> EndWeight:
    """Weight of an edge-edge sub-contact: 1 away from the edge ends, 0 when its closest points
    reach an end, where the vertex sub-contact (whose weight rises there) takes over; the product
    of ramps of the four end margins, and inside (0, 1) its gradient by the product rule (exact
    away from the kinks of the closest-point clamp). Each margin is computed once, with its
    gradient: computing the margins first and again with gradients inside (0, 1) took the H100's
    edge force kernel 28.0 against 25.4 µs (1e4 pile) and 360 against 343 µs (1e5)."""
    m1 = end_margin_gradient(a0, a1, b0, b1)
    m2 = end_margin_gradient(a1, a0, b0, b1)
    m3 = end_margin_gradient(b0, b1, a0, a1)
    m4 = end_margin_gradient(b1, b0, a0, a1)
    k = F1 / blend  # products, not divisions: a ramp's slope is mostly an exact zero (geometry.unit)
    r1 = ramp(m1.value * k)
    r2 = ramp(m2.value * k)
    r3 = ramp(m3.value * k)
    r4 = ramp(m4.value * k)
    out = EndWeight()
    out.value = r1 * r2 * r3 * r4
    zero = wp.vec3d(F0, F0, F0)
    out.a0 = zero
    out.a1 = zero
    out.b0 = zero
    out.b1 = zero
    if out.value > F0 and out.value < F1:
        c1 = ramp_slope(m1.value * k) * k * r2 * r3 * r4
        c2 = ramp_slope(m2.value * k) * k * r1 * r3 * r4
        c3 = ramp_slope(m3.value * k) * k * r1 * r2 * r4
        c4 = ramp_slope(m4.value * k) * k * r1 * r2 * r3
        out.a0 = c1 * m1.dv + c2 * m2.du + c3 * m3.ds0 + c4 * m4.ds0
        out.a1 = c1 * m1.du + c2 * m2.dv + c3 * m3.ds1 + c4 * m4.ds1
        out.b0 = c1 * m1.ds0 + c2 * m2.ds0 + c3 * m3.dv + c4 * m4.du
        out.b1 = c1 * m1.ds1 + c2 * m2.ds1 + c3 * m3.du + c4 * m4.dv
    return out


@wp.struct
class MarginGradient:
    """Gradient of a support margin m = n·d over the rigid motions of V and P (world frame)."""

    xv: wp.vec3d  # ∂m/∂x_V [1/m]
    tv: wp.vec3d  # ∂m/∂θ_V [1/rad]
    xp: wp.vec3d  # ∂m/∂x_P [1/m]
    tp: wp.vec3d  # ∂m/∂θ_P [1/rad]


@wp.func
def margin_gradient(kind: int, n: wp.vec3d, d: wp.vec3d, e: wp.vec3d, length: wp.float64, r_p: wp.vec3d,
                    r_q: wp.vec3d) -> MarginGradient:
    """∂m/∂(x_V, θ_V, x_P, θ_P) of m = n·d, with d fixed in V (d rotates with V) and n the unit
    vector from V's vertex p to the closest point q of P (distance `length`, r_p = p − x_V,
    r_q = q − x_P). On a face n is fixed in P; at a vertex of P n = (q − p)/|q − p|; on an edge
    (unit direction e, fixed in P) n = (I − eeᵀ)(q − p)/|..|, so sliding along e leaves n."""
    out = MarginGradient()
    dxn = wp.cross(d, n)
    zero = wp.vec3d(F0, F0, F0)
    out.xv = zero
    out.tv = dxn
    out.xp = zero
    out.tp = -dxn
    if kind == KIND_FACE:
        return out
    inv = F1 / length  # a product, not a division (geometry.unit)
    if kind == KIND_EDGE:
        k = wp.cross(n, e)
        g = (wp.dot(d, k) * inv) * k
        out.tp = wp.cross(r_q, g) - wp.dot(d, e) * wp.cross(e, n)
    else:
        g = (d - wp.dot(n, d) * n) * inv
        out.tp = wp.cross(r_q, g)
    out.xv = -g
    out.tv = dxn - wp.cross(r_p, g)
    out.xp = g
    return out
