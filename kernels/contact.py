"""Contact forces between dilated polyhedra: one thread per potential pair (SPEC §3).

Per sub-contact (see narrow_phase): Hertz normal force with overlap-rate damping
``F_n = k_n δ^1.5 + C_n δ^0.5 δ̇`` (clamped ≥ 0), ``k_n = 4/3 E* sqrt(R*)``,
``C_n = damp · k_n^(3/5) m*^(2/5)`` where ``damp = β(e) v_cal^(-1/5)`` comes from the restitution
mapping on the host (dpdem_warp.materials); tangential spring ``F_s* = -k_s |δ_s|^0.5 δ_s``,
``k_s = r_sn k_n``, plus tangential damping ``-r_sn C_n δ^0.5 v_t`` (a deliberate addition: without it
a sticking contact oscillates forever), capped by Coulomb ``μ F_n`` (δ_s rescaled to the cap on slip).

Tangential history lives in a double-buffered pool: the pair thread reads its entries of the
previous step (``hist_in``), keyed by feature, and writes the surviving ones to ``hist_out``.
Forces are summed per pair in registers, then added to both bodies with atomics.
"""
import warp as wp

from .geometry import F0, F1, HALF, ShapeGeometry, closest_on_segment, ramp, ramp_slope, support_margin
from .narrow_phase import KIND_EDGE, KIND_FACE, edge_vs_edge, vec_mask, outside_masks, vertex_mask, vertex_vs_polyhedron

wp.set_module_options({"enable_backward": False})

MAX_SUB = 16  # sub-contacts one pair may carry in one step (overflow raises on the host)
KEY_VB = wp.constant(1 << 12)  # key offset of B's vertices; edge pairs use 2*KEY_VB + ea*KEY_VB + eb
vec_sub_i = wp.types.vector(length=MAX_SUB, dtype=wp.int32)
vec_sub_d = wp.types.vector(length=MAX_SUB, dtype=wp.float64)

ERR_PAIR_OVERFLOW = 0
ERR_SUB_OVERFLOW = 1
ERR_POOL_OVERFLOW = 2
ERR_NAN_BODY = 3
ERR_NAN_STEP = 4
N_ERR = 5

FLAG_DYNAMIC = wp.constant(0)
FLAG_FIXED = wp.constant(1)
FLAG_KINEMATIC = wp.constant(2)


@wp.struct
class Bodies:
    """Per-body state and constants (world frame unless stated)."""

    x: wp.array(dtype=wp.vec3d)  # centre of mass [m]
    q: wp.array(dtype=wp.quatd)  # orientation, body -> world
    v: wp.array(dtype=wp.vec3d)  # linear velocity [m/s]
    w: wp.array(dtype=wp.vec3d)  # angular velocity, world frame [rad/s]
    f: wp.array(dtype=wp.vec3d)  # accumulated force [N]
    t: wp.array(dtype=wp.vec3d)  # accumulated torque about the COM [N m]
    shape: wp.array(dtype=wp.int32)
    material: wp.array(dtype=wp.int32)
    inv_mass: wp.array(dtype=wp.float64)  # 0 for fixed and kinematic bodies [1/kg]
    flags: wp.array(dtype=wp.int32)  # FLAG_DYNAMIC | FLAG_FIXED | FLAG_KINEMATIC


@wp.struct
class ContactLaw:
    """Material-pair tables (row-major n_mat × n_mat) and step constants."""

    n_mat: int
    estar: wp.array(dtype=wp.float64)  # effective modulus E* [Pa]
    rsn: wp.array(dtype=wp.float64)  # k_s / k_n
    mu: wp.array(dtype=wp.float64)  # Coulomb friction coefficient
    damp: wp.array(dtype=wp.float64)  # β(e) v_cal^(-1/5) [(s/m)^(1/5)]
    dt: wp.float64  # time step [s]
    blend: wp.float64  # width of the support-margin blend of sub-contact weights (sine of an angle)


@wp.struct
class PairList:
    """Potential pairs: body i owns slots i*max_per_body .. + count[i]-1; partner in other[]."""

    max_per_body: int
    count: wp.array(dtype=wp.int32)
    other: wp.array(dtype=wp.int32)
    bond: wp.array(dtype=wp.int32)  # bond index joining the pair, -1 if none


@wp.struct
class SlotList:
    """Compact list of pair slots: slot[0 .. n[0]-1] (capacity: every slot of the PairList)."""

    slot: wp.array(dtype=wp.int32)
    n: wp.array(dtype=wp.int32)  # [1]


@wp.struct
class History:
    """One side of the double-buffered tangential-history pool."""

    start: wp.array(dtype=wp.int32)  # per pair slot: first entry in the pool
    count: wp.array(dtype=wp.int32)  # per pair slot: number of entries
    key: wp.array(dtype=wp.int32)  # feature key of the sub-contact
    slip: wp.array(dtype=wp.vec3d)  # tangential spring displacement δ_s, world frame [m]
    used: wp.array(dtype=wp.int32)  # [1] entries allocated this step
    stiff: wp.array(dtype=wp.float64)  # per pair slot: sum of w k_n over its sub-contacts [N/m^1.5]


@wp.struct
class Diagnostics:
    """Optional per-slot narrow-phase output (tests, debugging); enabled when on == 1."""

    on: int
    count: wp.array(dtype=wp.int32)  # sub-contacts of the pair
    depth: wp.array(dtype=wp.float64)  # largest overlap δ [m]
    normal: wp.array(dtype=wp.vec3d)  # its normal, A -> B, world
    energy: wp.array(dtype=wp.float64)  # elastic energy stored in the pair's springs [J]


@wp.struct
class SubForce:
    f_visc: wp.vec3d  # damping + tangential force on B at the contact point, world [N]
    f_el: wp.float64  # elastic normal force magnitude w k_n δ^1.5 [N]
    slip: wp.vec3d  # updated δ_s [m]
    energy: wp.float64  # elastic energy: 2/5 w k_n δ^2.5 + 2/5 k_s |δ_s|^2.5 [J]


FOUR_THIRDS = wp.constant(wp.float64(4.0) / wp.float64(3.0))
TWO_THIRDS = wp.constant(wp.float64(2.0) / wp.float64(3.0))
TWO_FIFTHS = wp.constant(wp.float64(2.0) / wp.float64(5.0))
THREE_FIFTHS = wp.constant(wp.float64(3.0) / wp.float64(5.0))


@wp.struct
class SubGeometry:
    """One sub-contact of a pair, from its feature index k (world frame; n from A to B)."""

    valid: int
    key: int  # feature key (tangential history)
    delta: wp.float64  # overlap r_A + r_B - d [m]
    n: wp.vec3d
    c: wp.vec3d  # contact point: middle of the overlap [m]
    rstar: wp.float64  # effective radius of the touching features [m]
    weight: wp.float64  # in (0, 1]: hand-over weight between feature families
    dw_xa: wp.vec3d  # ∂w/∂x_A [1/m]
    dw_ta: wp.vec3d  # ∂w/∂θ_A, θ a small rotation vector (world) [1/rad]
    dw_xb: wp.vec3d  # ∂w/∂x_B [1/m]
    dw_tb: wp.vec3d  # ∂w/∂θ_B [1/rad]


@wp.func
def end_margin(v: wp.vec3d, u: wp.vec3d, b0: wp.vec3d, b1: wp.vec3d) -> wp.float64:
    """Support margin of segment end v (other end u) toward segment b: 0 when the closest point
    of the segment to b reaches v (where v's own vertex sub-contact takes over)."""
    q = b0 + closest_on_segment(v, b0, b1) * (b1 - b0)
    return wp.dot(wp.normalize(u - v), wp.normalize(q - v))


@wp.func
def edge_end_weight(a0: wp.vec3d, a1: wp.vec3d, b0: wp.vec3d, b1: wp.vec3d, blend: wp.float64) -> wp.float64:
    """Weight of an edge-edge sub-contact: 1 away from the edge ends, 0 when its closest points
    reach an end, where the vertex sub-contact (whose weight rises there) takes over."""
    w = ramp(end_margin(a0, a1, b0, b1) / blend) * ramp(end_margin(a1, a0, b0, b1) / blend)
    return w * ramp(end_margin(b0, b1, a0, a1) / blend) * ramp(end_margin(b1, b0, a0, a1) / blend)


@wp.func
def edge_weight_gradient(a0: wp.vec3d, a1: wp.vec3d, b0: wp.vec3d, b1: wp.vec3d, blend: wp.float64, h: wp.float64,
                         end: int) -> wp.vec3d:
    """∂w/∂(segment end `end`: 0 a0, 1 a1, 2 b0, 3 b1) of edge_end_weight, by central differences
    with step h [m] (w depends on the four ends alone; same frame as the inputs) [1/m]."""
    out = wp.vec3d(F0, F0, F0)
    for i in range(3):
        e = wp.vec3d(F0, F0, F0)
        e[i] = h
        up = wp.float64(0.0)
        dn = wp.float64(0.0)
        if end == 0:
            up = edge_end_weight(a0 + e, a1, b0, b1, blend)
            dn = edge_end_weight(a0 - e, a1, b0, b1, blend)
        elif end == 1:
            up = edge_end_weight(a0, a1 + e, b0, b1, blend)
            dn = edge_end_weight(a0, a1 - e, b0, b1, blend)
        elif end == 2:
            up = edge_end_weight(a0, a1, b0 + e, b1, blend)
            dn = edge_end_weight(a0, a1, b0 - e, b1, blend)
        else:
            up = edge_end_weight(a0, a1, b0, b1 + e, blend)
            dn = edge_end_weight(a0, a1, b0, b1 - e, blend)
        out[i] = (up - dn) / (wp.float64(2.0) * h)
    return out


@wp.func
def edge_sub_contact(geom: ShapeGeometry, sa: int, sb: int, ea: int, eb: int, a0: wp.vec3d, a1: wp.vec3d,
                     R_ba: wp.quatd, t_ba: wp.vec3d, xa: wp.vec3d, qa: wp.quatd, xb: wp.vec3d, qb: wp.quatd,
                     blend: wp.float64) -> SubGeometry:
    """Edge ea of A (ends a0, a1 given in B's frame) against edge eb of B, by the crossing point on
    B's edge measured against P_A: its distance is continuous whether A's closest feature is edge
    a itself or one of a's two faces (an edge lying over a face and crossing its boundary), so no
    normal-cone switch is needed. The end weight's gradient comes from differences of the weight
    alone (it depends on the four segment ends), chained to the rigid motions of A and B."""
    out = SubGeometry()
    out.valid = 0
    out.weight = F0
    out.key = 2 * KEY_VB + ea * KEY_VB + eb
    ra = geom.radius[sa]
    rb = geom.radius[sb]
    gap = ra + rb
    vb0 = geom.vert_start[sb]
    evb = geom.edge_v[geom.edge_start[sb] + eb]
    b0 = geom.vert[vb0 + evb[0]]
    b1 = geom.vert[vb0 + evb[1]]
    eh = edge_vs_edge(a0, a1, b0, b1)
    if eh.valid == 0:
        return out
    efa = geom.edge_f[geom.edge_start[sa] + ea]
    p = wp.quat_rotate(R_ba, eh.pb) + t_ba
    h = vertex_vs_polyhedron(geom, sa, p, wp.float64(1.0e-9) * geom.bound[sa])
    near_a = (h.kind == KIND_EDGE and h.feature == ea) or (
        h.kind == KIND_FACE and (h.feature == efa[0] or h.feature == efa[1]))
    if not near_a:
        return out
    n_a = h.normal
    out.delta = gap - h.sep
    q = h.point
    if out.delta <= F0:
        return out
    out.weight = edge_end_weight(a0, a1, b0, b1, blend)
    out.rstar = wp.sqrt(ra * rb)
    out.n = wp.quat_rotate(qa, n_a)
    out.c = wp.quat_rotate(qa, HALF * (q + ra * n_a + p - rb * n_a)) + xa
    out.valid = int(out.weight > F0)
    if out.weight > F0 and out.weight < F1:
        # step: at 1e-7 of the body sizes 1 % of the gradients were off by > 1e-4 (not converged;
        # tests/test_weight_gradient.py), at 1e-9 the 99th percentile is 3e-6
        hx = wp.float64(1.0e-9) * (geom.bound[sa] + geom.bound[sb])
        g0 = wp.quat_rotate(qb, edge_weight_gradient(a0, a1, b0, b1, blend, hx, 0))
        g1 = wp.quat_rotate(qb, edge_weight_gradient(a0, a1, b0, b1, blend, hx, 1))
        g2 = wp.quat_rotate(qb, edge_weight_gradient(a0, a1, b0, b1, blend, hx, 2))
        g3 = wp.quat_rotate(qb, edge_weight_gradient(a0, a1, b0, b1, blend, hx, 3))
        xab = xb - xa  # A's edge ends about A's centre: rotate(qb, a) + xb - xa
        out.dw_xa = g0 + g1
        out.dw_ta = wp.cross(wp.quat_rotate(qb, a0) + xab, g0) + wp.cross(wp.quat_rotate(qb, a1) + xab, g1)
        out.dw_xb = g2 + g3
        out.dw_tb = wp.cross(wp.quat_rotate(qb, b0), g2) + wp.cross(wp.quat_rotate(qb, b1), g3)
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
    if kind == KIND_EDGE:
        k = wp.cross(n, e)
        g = (wp.dot(d, k) / length) * k
        out.tp = wp.cross(r_q, g) - wp.dot(d, e) * wp.cross(e, n)
    else:
        g = (d - wp.dot(n, d) * n) / length
        out.tp = wp.cross(r_q, g)
    out.xv = -g
    out.tv = dxn - wp.cross(r_p, g)
    out.xp = g
    return out


@wp.func
def vertex_sub_contact(geom: ShapeGeometry, sv: int, sp: int, kv: int, R_vp: wp.quatd, t_vp: wp.vec3d,
                       R_pv: wp.quatd, qv: wp.quatd, qp: wp.quatd, xp: wp.vec3d, blend: wp.float64) -> SubGeometry:
    """Vertex kv of shape sv (the vertex body V) against the base polyhedron of shape sp (body P);
    R_vp, t_vp map V's frame into P's, R_pv back. Returns n from V toward P (world), the weight
    w = 1 − ramp(m/blend) from V's support margin m, and w's exact gradient, V in the A slots
    (U = w(m) φ: the generalised force of the weight is −φ ∇w)."""
    out = SubGeometry()
    out.valid = 0
    out.weight = F0
    out.key = kv
    rv = geom.radius[sv]
    rp = geom.radius[sp]
    gap = rv + rp
    vb = geom.vert[geom.vert_start[sv] + kv]
    p = wp.quat_rotate(R_vp, vb) + t_vp
    if wp.length(p) > geom.bound[sp] - rp + gap:
        return out
    h = vertex_vs_polyhedron(geom, sp, p, wp.float64(1.0e-9) * geom.bound[sp])
    out.delta = gap - h.sep
    if out.delta <= F0:
        return out
    n_p = -h.normal
    sm = support_margin(geom, sv, kv, wp.quat_rotate(R_pv, n_p))
    out.weight = F1 - ramp(sm.value / blend)
    out.rstar = rv
    out.n = wp.quat_rotate(qp, n_p)
    out.c = wp.quat_rotate(qp, HALF * (p + rv * n_p + h.point - rp * n_p)) + xp
    out.valid = int(out.weight > F0)
    slope = ramp_slope(sm.value / blend) / blend  # -dw/dm
    if slope > F0:
        e = wp.vec3d(F0, F0, F0)
        if h.kind == KIND_EDGE:
            ev = geom.edge_v[geom.edge_start[sp] + h.feature]
            v0 = geom.vert_start[sp]
            e = wp.quat_rotate(qp, wp.normalize(geom.vert[v0 + ev[1]] - geom.vert[v0 + ev[0]]))
        # the floor keeps the gradient finite when a vertex nears P's edge deep inside the overlap
        mg = margin_gradient(h.kind, out.n, wp.quat_rotate(qv, sm.direction), e,
                             wp.max(h.sep, wp.float64(0.05) * gap), wp.quat_rotate(qv, vb), wp.quat_rotate(qp, h.point))
        out.dw_xa = -slope * mg.xv
        out.dw_ta = -slope * mg.tv
        out.dw_xb = -slope * mg.xp
        out.dw_tb = -slope * mg.tp
    return out


@wp.struct
class PairFrames:
    """Relative frames of a pair: p_B = R_ab p_A + t_ab maps A's body frame into B's; R_ba, t_ba back."""

    R_ab: wp.quatd
    t_ab: wp.vec3d
    R_ba: wp.quatd
    t_ba: wp.vec3d


@wp.func
def pair_frames(xa: wp.vec3d, qa: wp.quatd, xb: wp.vec3d, qb: wp.quatd) -> PairFrames:
    out = PairFrames()
    out.R_ab = wp.quat_inverse(qb) * qa
    out.t_ab = wp.quat_rotate_inv(qb, xa - xb)
    out.R_ba = wp.quat_inverse(out.R_ab)
    out.t_ba = wp.quat_rotate_inv(qa, xb - xa)
    return out


@wp.func
def sub_contact_in_frames(geom: ShapeGeometry, sa: int, sb: int, k: int, fr: PairFrames, xa: wp.vec3d, qa: wp.quatd,
                          xb: wp.vec3d, qb: wp.quatd, blend: wp.float64) -> SubGeometry:
    """Sub-contact k of the pair (A, B) given the relative frames fr: k < V_A vertex k of A against P_B; k < V_A + V_B a vertex of B against P_A;
    else an edge pair (edge of A, edge of B) by its crossing point."""
    nva = geom.vert_count[sa]
    nvb = geom.vert_count[sb]
    if k < nva:
        return vertex_sub_contact(geom, sa, sb, k, fr.R_ab, fr.t_ab, fr.R_ba, qa, qb, xb, blend)
    if k < nva + nvb:
        out = vertex_sub_contact(geom, sb, sa, k - nva, fr.R_ba, fr.t_ba, fr.R_ab, qb, qa, xa, blend)
        out.key = KEY_VB + k - nva
        out.n = -out.n  # the vertex is B's: A -> B is from the polyhedron to the vertex
        dw_x = out.dw_xa  # V is B here: swap the gradient slots
        dw_t = out.dw_ta
        out.dw_xa = out.dw_xb
        out.dw_ta = out.dw_tb
        out.dw_xb = dw_x
        out.dw_tb = dw_t
        return out
    neb = geom.edge_count[sb]
    ke = k - nva - nvb
    ea = ke / neb
    eb = ke - ea * neb
    eva = geom.edge_v[geom.edge_start[sa] + ea]
    va0 = geom.vert_start[sa]
    a0 = wp.quat_rotate(fr.R_ab, geom.vert[va0 + eva[0]]) + fr.t_ab
    a1 = wp.quat_rotate(fr.R_ab, geom.vert[va0 + eva[1]]) + fr.t_ab
    return edge_sub_contact(geom, sa, sb, ea, eb, a0, a1, fr.R_ba, fr.t_ba, xa, qa, xb, qb, blend)


@wp.func
def sub_contact(geom: ShapeGeometry, sa: int, sb: int, k: int, xa: wp.vec3d, qa: wp.quatd, xb: wp.vec3d,
                qb: wp.quatd, blend: wp.float64) -> SubGeometry:
    """Sub-contact k of the pair (A, B) at poses (xa, qa), (xb, qb) (world frame)."""
    return sub_contact_in_frames(geom, sa, sb, k, pair_frames(xa, qa, xb, qb), xa, qa, xb, qb, blend)


@wp.func
def elastic_energy(estar: wp.float64, g: SubGeometry) -> wp.float64:
    """Weighted Hertz energy w · 2/5 k_n δ^2.5 of a sub-contact [J]."""
    if g.valid == 0:
        return F0
    kn = FOUR_THIRDS * estar * wp.sqrt(g.rstar)
    return g.weight * TWO_FIFTHS * kn * g.delta * g.delta * wp.sqrt(g.delta)


@wp.func
def find_slip(h: History, start: int, count: int, key: int) -> wp.vec3d:
    """Previous-step δ_s of the sub-contact with this key (zero if it is new)."""
    for k in range(count):
        if h.key[start + k] == key:
            return h.slip[start + k]
    return wp.vec3d(F0, F0, F0)


@wp.func
def hertz_force(law: ContactLaw, mp: int, m_eff: wp.float64, k_pair: wp.float64, g: SubGeometry,
                v_rel: wp.vec3d, slip_old: wp.vec3d) -> SubForce:
    """Force on B of one sub-contact (v_rel = velocity of B minus A at the contact point).

    Damping: C_i = β w k_i (m*/K)^(2/5) with K the pair's total w k over its sub-contacts (last
    step's), so n parallel sub-contacts damp like one contact of stiffness K (restitution holds
    for a resting face as for a vertex)."""
    out = SubForce()
    kn = g.weight * FOUR_THIRDS * law.estar[mp] * wp.sqrt(g.rstar)
    K = wp.max(k_pair, kn)
    cn = law.damp[mp] * kn * wp.pow(m_eff / K, TWO_FIFTHS)
    n = g.n
    delta = g.delta
    vn = wp.dot(v_rel, n)
    sq = wp.sqrt(delta)
    f_el = kn * delta * sq
    fn = wp.max(f_el - cn * sq * vn, F0)
    # tangential spring: carry δ_s into the current tangent plane (keep its length), then add v_t dt
    s_len = wp.length(slip_old)
    slip = slip_old - wp.dot(slip_old, n) * n
    sl = wp.length(slip)
    if sl > F0:
        slip = slip * (s_len / sl)
    slip = slip + (v_rel - vn * n) * law.dt
    ks = law.rsn[mp] * kn
    sl = wp.length(slip)
    # tangential damping (not in the paper, whose sticking contacts ring forever): the normal
    # damping law scaled by r_sn, on the tangential sliding velocity; inside the Coulomb cap
    ft = -ks * wp.sqrt(sl) * slip - law.rsn[mp] * cn * sq * (v_rel - vn * n)
    ftl = wp.length(ft)
    cap = law.mu[mp] * fn
    if ftl > cap:
        if cap > F0:
            ft = ft * (cap / ftl)
            slip = slip * (wp.pow(cap / ks, TWO_THIRDS) / sl)
        else:
            ft = wp.vec3d(F0, F0, F0)
            slip = wp.vec3d(F0, F0, F0)
    out.f_visc = (fn - f_el) * n + ft
    out.f_el = f_el
    out.slip = slip
    sl = wp.length(slip)
    out.energy = TWO_FIFTHS * (kn * delta * delta * sq + ks * sl * sl * wp.sqrt(sl))
    return out


@wp.func
def edge_near(p0: wp.vec3d, p1: wp.vec3d, centre: wp.vec3d, reach: wp.float64) -> bool:
    """True if segment p0p1 comes within reach of centre (same frame)."""
    u = closest_on_segment(centre, p0, p1)
    return wp.length(p0 + u * (p1 - p0) - centre) <= reach


@wp.func
def a_edge_candidate(geom: ShapeGeometry, sa: int, ea: int, R_ab: wp.quatd, t_ab: wp.vec3d,
                     reach_b: wp.float64) -> bool:
    """Edge ea of A (mapped into B's frame) comes within reach_b of B's centre."""
    eva = geom.edge_v[geom.edge_start[sa] + ea]
    va0 = geom.vert_start[sa]
    a0 = wp.quat_rotate(R_ab, geom.vert[va0 + eva[0]]) + t_ab
    a1 = wp.quat_rotate(R_ab, geom.vert[va0 + eva[1]]) + t_ab
    return edge_near(a0, a1, wp.vec3d(F0, F0, F0), reach_b)


@wp.func
def b_edge_candidate(geom: ShapeGeometry, sb: int, eb: int, mask_b: vec_mask, t_ab: wp.vec3d,
                     reach_a: wp.float64) -> bool:
    """Edge eb of B may come within the gap of P_A: its ends share no outside plane of A (exact)
    and it comes within reach_a of A's centre (t_ab, B's frame)."""
    evb = geom.edge_v[geom.edge_start[sb] + eb]
    if (vertex_mask(mask_b, evb[0]) & vertex_mask(mask_b, evb[1])) != wp.uint32(0):
        return False
    vb0 = geom.vert_start[sb]
    return edge_near(geom.vert[vb0 + evb[0]], geom.vert[vb0 + evb[1]], t_ab, reach_a)


@wp.func
def has_bit(bits: wp.uint64, e: int) -> bool:
    return ((bits >> wp.uint64(e)) & wp.uint64(1)) != wp.uint64(0)


EDGE_BITS = 64  # edges per shape whose candidacy is precomputed as bits (the rest: tested in the loop)


@wp.func
def pair_contact(geom: ShapeGeometry, bodies: Bodies, law: ContactLaw, pairs: PairList, slot: int, hist_in: History,
                 hist_out: History, errors: wp.array(dtype=wp.int32), diag: Diagnostics):
    """Every sub-contact of the pair in this slot, its force and tangential history. Features that
    cannot touch are skipped by exact tests (outside masks of the vertices, edges whose ends share
    an outside plane) and the bounding-sphere reach."""
    a = slot / pairs.max_per_body
    b = pairs.other[slot]
    sa = bodies.shape[a]
    sb = bodies.shape[b]
    xa = bodies.x[a]
    xb = bodies.x[b]
    qa = bodies.q[a]
    qb = bodies.q[b]
    gap = geom.radius[sa] + geom.radius[sb]
    fr = pair_frames(xa, qa, xb, qb)

    va = bodies.v[a]
    vb = bodies.v[b]
    wa = bodies.w[a]
    wb = bodies.w[b]
    m_eff = wp.float64(1.0) / (bodies.inv_mass[a] + bodies.inv_mass[b])
    mp = bodies.material[a] * law.n_mat + bodies.material[b]
    estar = law.estar[mp]
    h_start = hist_in.start[slot]
    h_count = hist_in.count[slot]
    k_pair = hist_in.stiff[slot]

    keys = vec_sub_i()
    slip_x = vec_sub_d()
    slip_y = vec_sub_d()
    slip_z = vec_sub_d()
    nsub = int(0)
    fa = wp.vec3d(F0, F0, F0)
    ta = wp.vec3d(F0, F0, F0)
    fb = wp.vec3d(F0, F0, F0)
    tb = wp.vec3d(F0, F0, F0)
    best_depth = F0
    best_n = wp.vec3d(F0, F0, F0)
    energy = F0
    stiff = F0
    overflow = int(0)

    # which features can touch: outside masks of both vertex sets, then candidate edges as bits
    mask_a = outside_masks(geom, sa, sb, fr.R_ab, fr.t_ab, gap)
    mask_b = outside_masks(geom, sb, sa, fr.R_ba, fr.t_ba, gap)
    nva = geom.vert_count[sa]
    nvab = nva + geom.vert_count[sb]
    nea = geom.edge_count[sa]
    neb = geom.edge_count[sb]
    reach_a = geom.bound[sa] - geom.radius[sa] + gap
    reach_b = geom.bound[sb] - geom.radius[sb] + gap
    bits_a = wp.uint64(0)
    for e in range(wp.min(nea, EDGE_BITS)):
        if a_edge_candidate(geom, sa, e, fr.R_ab, fr.t_ab, reach_b):
            bits_a = bits_a | (wp.uint64(1) << wp.uint64(e))
    bits_b = wp.uint64(0)
    for e in range(wp.min(neb, EDGE_BITS)):
        if b_edge_candidate(geom, sb, e, mask_b, fr.t_ab, reach_a):
            bits_b = bits_b | (wp.uint64(1) << wp.uint64(e))
    n_feat = nvab + nea * neb
    if (bits_a == wp.uint64(0) and nea <= EDGE_BITS) or (bits_b == wp.uint64(0) and neb <= EDGE_BITS):
        n_feat = nvab

    k = int(0)
    while k < n_feat:
        nxt = k + 1
        cand = bool(False)
        if k < nva:
            cand = vertex_mask(mask_a, k) == wp.uint32(0)
        elif k < nvab:
            cand = vertex_mask(mask_b, k - nva) == wp.uint32(0)
        else:
            ea = (k - nvab) / neb
            eb = (k - nvab) - ea * neb
            near_a = bool(False)
            if ea < EDGE_BITS:
                near_a = has_bit(bits_a, ea)
            else:
                near_a = a_edge_candidate(geom, sa, ea, fr.R_ab, fr.t_ab, reach_b)
            if not near_a:
                nxt = nvab + (ea + 1) * neb  # skip the rest of A's edge ea
            elif eb < EDGE_BITS:
                cand = has_bit(bits_b, eb)
            else:
                cand = b_edge_candidate(geom, sb, eb, mask_b, fr.t_ab, reach_a)
        g = SubGeometry()
        g.valid = 0
        if cand:
            g = sub_contact_in_frames(geom, sa, sb, k, fr, xa, qa, xb, qb, law.blend)
        if g.valid == 1:
            c = g.c
            v_rel = (vb + wp.cross(wb, c - xb)) - (va + wp.cross(wa, c - xa))
            sf = hertz_force(law, mp, m_eff, k_pair, g, v_rel, find_slip(hist_in, h_start, h_count, g.key))
            fb = fb + sf.f_visc
            tb = tb + wp.cross(c - xb, sf.f_visc)
            fa = fa - sf.f_visc
            ta = ta - wp.cross(c - xa, sf.f_visc)
            # -∇(w φ): w times the Hertz force, plus φ times minus the weight's gradient
            fel = sf.f_el * g.n
            phi = elastic_energy(estar, g) / g.weight
            fb = fb + fel - phi * g.dw_xb
            tb = tb + wp.cross(c - xb, fel) - phi * g.dw_tb
            fa = fa - fel - phi * g.dw_xa
            ta = ta - wp.cross(c - xa, fel) - phi * g.dw_ta
            energy += sf.energy
            stiff += g.weight * FOUR_THIRDS * estar * wp.sqrt(g.rstar)
            if g.delta > best_depth:
                best_depth = g.delta
                best_n = g.n
            if nsub < MAX_SUB:
                keys[nsub] = g.key
                slip_x[nsub] = sf.slip[0]
                slip_y[nsub] = sf.slip[1]
                slip_z[nsub] = sf.slip[2]
                nsub += 1
            else:
                overflow = 1
        k = nxt
    if overflow == 1:
        errors[ERR_SUB_OVERFLOW] = 1
    if diag.on == 1:
        diag.count[slot] = nsub
        diag.depth[slot] = best_depth
        diag.normal[slot] = best_n
        diag.energy[slot] = energy
    if nsub == 0:
        return
    wp.atomic_add(bodies.f, a, fa)
    wp.atomic_add(bodies.t, a, ta)
    wp.atomic_add(bodies.f, b, fb)
    wp.atomic_add(bodies.t, b, tb)
    hist_out.stiff[slot] = stiff
    base = wp.atomic_add(hist_out.used, 0, nsub)
    if base + nsub > hist_out.key.shape[0]:
        errors[ERR_POOL_OVERFLOW] = 1
        return
    hist_out.start[slot] = base
    hist_out.count[slot] = nsub
    for m in range(nsub):
        hist_out.key[base + m] = keys[m]
        hist_out.slip[base + m] = wp.vec3d(slip_x[m], slip_y[m], slip_z[m])


@wp.kernel(grid_stride=True)
def contact_forces(
    geom: ShapeGeometry,
    bodies: Bodies,
    law: ContactLaw,
    pairs: PairList,
    touching: SlotList,
    hist_in: History,
    hist_out: History,
    errors: wp.array(dtype=wp.int32),
    diag: Diagnostics,
):
    """Thread per pair left by the cull (pair_cull.cull_pairs). The work sits in a function so that
    the idle threads of the fixed launch allocate none of its locals (they cost ~70 ns each on CPU)."""
    k = wp.tid()
    if k >= touching.n[0]:
        return
    pair_contact(geom, bodies, law, pairs, touching.slot[k], hist_in, hist_out, errors, diag)
