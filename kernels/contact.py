"""Contact forces between dilated polyhedra: one thread per candidate sub-contact (SPEC §3).

Per sub-contact (see narrow_phase): Hertz normal force with overlap-rate damping
``F_n = k_n δ^1.5 + C_n δ^0.5 δ̇`` (clamped ≥ 0), ``k_n = 4/3 E* sqrt(R*)``,
``C_n = damp · k_n^(3/5) m*^(2/5)`` where ``damp = β(e) v_cal^(-1/5)`` comes from the restitution
mapping on the host (dpdem_warp.materials); tangential spring ``F_s* = -k_s |δ_s|^0.5 δ_s``,
``k_s = r_sn k_n``, plus tangential damping ``-r_sn C_n δ^0.5 v_t`` (a deliberate addition: without it
a sticking contact oscillates forever), capped by Coulomb ``μ F_n`` (δ_s rescaled to the cap on slip).

When the sub-contact list is due (collision.CollisionPipeline): the cull (pair_cull) keeps the
pairs that may touch and contact_candidates lists, per pair, the features that may touch (vertex
sub-contacts and edge pairs, in two families), both within the list margin; every step the
listed edge pairs are tested again exactly and the listed vertices screened against the face
planes and by their hinted feature, then one thread per feature left evaluates it (vertex_contact_forces,
edge_contact_forces) and adds its force and torque to both bodies with atomics. Spreading a
pair's features over threads keeps the threads of a GPU warp on the same short path instead of
one thread looping over every feature of its pair. The list doubles as the tangential history:
each entry keeps its spring δ_s and the closest feature its search found, and the next step looks
both up by feature in the previous step's list (``hist_in``: previous_entry for a vertex,
previous_edge_entry along the pair's list for an edge pair); the feature is tried first, as a
hint (narrow_phase.hinted_hit).
"""
import warp as wp

from .accumulate import add_scalar, add_wrench
from .geometry import F0, F1, HALF, ShapeGeometry, ramp, ramp_slope, support_margin, unit
from .handover import edge_end_weight, margin_gradient
from .narrow_phase import (KIND_EDGE, KIND_FACE, NO_HINT, bounding_reach, crossed_normal, edge_vs_edge,
                           feature_tolerance, hint_of, plain_hint, plane_distance, vertex_vs_polyhedron_hinted)

wp.set_module_options({"enable_backward": False})

ERR_PAIR_OVERFLOW = 0
ERR_POOL_OVERFLOW = 1  # bit 1: vertex family, bit 2: edge family, bit 4: edge-pair work list
ERR_EDGE_FAMILY_BIT = wp.constant(2)
ERR_EDGE_WORK_BIT = wp.constant(4)
ERR_NAN_BODY = 2
ERR_NAN_STEP = 3
N_ERR = 4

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
    """One side of the double-buffered sub-contact list, which is also the tangential history.

    Every pair left by the cull lists its candidate features (those that may touch) in one pool:
    vertex sub-contacts in entries [0, v_cap), edge pairs in [v_cap, size). The vertex family is
    listed when the list is made and then held by both sides, a pair's entries contiguous; the edge
    family is written every step, in the order the edge pairs pass their tests, each pair's entries
    linked in a list (e_head, e_next). The force pass writes each entry's spring δ_s (zero where
    the candidate did not touch); the next step finds it by (slot, feature)."""

    v_start: wp.array(dtype=wp.int32)  # per pair slot: first vertex-family entry
    v_count: wp.array(dtype=wp.int32)  # per pair slot: its number of vertex-family entries
    # per pair slot: an edge-family entry of the pair, -1 if none; every head of the side a step
    # writes is -1 at its start (the step before empties them: edge_contact_forces)
    e_head: wp.array(dtype=wp.int32)
    e_next: wp.array(dtype=wp.int32)  # per edge entry (index - v_cap): the pair's next one, -1 at the end
    # per edge entry of this step (index - v_cap): last step's entry of its feature, -1; written by
    # the planes pass for the force kernel of the same step, so both sides share one array
    e_prev: wp.array(dtype=wp.int32)
    stiff: wp.array(dtype=wp.float64)  # per pair slot: sum of w k_n over its touching sub-contacts [N/m^1.5]
    slot: wp.array(dtype=wp.int32)  # per entry: its pair slot
    feature: wp.array(dtype=wp.int32)  # per entry: feature index k (sub_contact)
    slip: wp.array(dtype=wp.vec3d)  # per entry: tangential spring displacement δ_s, world frame [m]
    hint: wp.array(dtype=wp.int32)  # per entry: SubGeometry.hint this step (a guess for the next)
    used: wp.array(dtype=wp.int32)  # [3] entries: vertex family (at the listing), edge family, screened
    screened: wp.array(dtype=wp.int32)  # this step's vertex-family entries that may touch (used[2] of them)
    screened_prev: wp.array(dtype=wp.int32)  # per screened entry: its entry of last step's list, -1 (previous_entry)
    screened_hint: wp.array(dtype=wp.int32)  # per screened entry: its feature hint from last step, NO_HINT
    v_cap: int  # entries of the vertex family (the edge family has the rest)


@wp.struct
class Diagnostics:
    """Optional per-slot narrow-phase output (tests, debugging): contact_diagnostics writes it."""

    count: wp.array(dtype=wp.int32)  # sub-contacts of the pair
    depth: wp.array(dtype=wp.float64)  # largest overlap δ [m]
    normal: wp.array(dtype=wp.vec3d)  # its normal, A -> B, world
    energy: wp.array(dtype=wp.float64)  # elastic energy stored in the pair's springs [J]


@wp.struct
class SubForce:
    f_visc: wp.vec3d  # damping + tangential force on B at the contact point, world [N]
    f_el: wp.float64  # elastic normal force magnitude w k_n δ^1.5 [N]
    slip: wp.vec3d  # updated δ_s [m]


FOUR_THIRDS = wp.constant(wp.float64(4.0) / wp.float64(3.0))
TWO_THIRDS = wp.constant(wp.float64(2.0) / wp.float64(3.0))
TWO_FIFTHS = wp.constant(wp.float64(2.0) / wp.float64(5.0))


@wp.struct
class SubGeometry:
    """One sub-contact of a pair, from its feature index k (world frame; n from A to B)."""

    valid: int
    delta: wp.float64  # overlap r_A + r_B - d [m]
    n: wp.vec3d
    c: wp.vec3d  # contact point: middle of the overlap [m]
    rstar: wp.float64  # effective radius of the touching features [m]
    weight: wp.float64  # in (0, 1]: hand-over weight between feature families
    dw_xa: wp.vec3d  # ∂w/∂x_A [1/m]
    dw_ta: wp.vec3d  # ∂w/∂θ_A, θ a small rotation vector (world) [1/rad]
    dw_xb: wp.vec3d  # ∂w/∂x_B [1/m]
    dw_tb: wp.vec3d  # ∂w/∂θ_B [1/rad]
    hint: int  # the closest feature found on the polyhedron searched (narrow_phase.hint_of), for the next step


@wp.func
def no_sub_contact(hint: int) -> SubGeometry:
    """A SubGeometry that does not touch (valid 0, weight 0), carrying the hint on (without a
    HINT_CHECKED mark: it was this step's point's)."""
    out = SubGeometry()
    out.valid = 0
    out.weight = F0
    out.hint = plain_hint(hint)
    return out


@wp.func
def edge_sub_contact(geom: ShapeGeometry, sa: int, sb: int, ea: int, eb: int, a0: wp.vec3d, a1: wp.vec3d,
                     R_ba: wp.quatd, t_ba: wp.vec3d, xa: wp.vec3d, qa: wp.quatd, xb: wp.vec3d, qb: wp.quatd,
                     blend: wp.float64, hint: int) -> SubGeometry:
    """Edge ea of A (ends a0, a1 given in B's frame) against edge eb of B, by the crossing point on
    B's edge measured against P_A: its distance is continuous whether A's closest feature is edge
    a itself or one of a's two faces (an edge lying over a face and crossing its boundary), so no
    normal-cone switch is needed. Deep overlap (base polyhedra intersecting) has two rules: edges
    that have passed through each other take their common normal (crossed_normal), and an edge b
    inside P_A whose faces look away from A along the normal (a back edge pushed in) gives no
    sub-contact. The end weight depends on the four segment ends alone; its gradient over them
    (handover.edge_end_weight, analytic) is chained to the rigid motions of A and B. hint: a guess of
    the crossing point's closest feature on P_A (see vertex_sub_contact)."""
    out = no_sub_contact(hint)
    ra = geom.radius[sa]
    rb = geom.radius[sb]
    gap = ra + rb
    vb0 = geom.vert_start[sb]
    evb = geom.edge_v[geom.edge_start[sb] + eb]
    b0 = geom.vert[vb0 + evb[0]]
    b1 = geom.vert[vb0 + evb[1]]
    eh = edge_vs_edge(a0, a1 - a0, b0, b1 - b0)
    if eh.valid == 0:
        return out
    efa = geom.edge_f[geom.edge_start[sa] + ea]
    p = wp.quat_rotate(R_ba, eh.pb) + t_ba
    h = vertex_vs_polyhedron_hinted(geom, sa, p, feature_tolerance(geom, sa), wp.float64(1.0e300), hint)
    out.hint = hint_of(h)
    near_a = (h.kind == KIND_EDGE and h.feature == ea) or (
        h.kind == KIND_FACE and (h.feature == efa[0] or h.feature == efa[1]))
    if not near_a:
        return out
    crossed = crossed_normal(geom, sa, sb, efa, eb, a0, a1, b0, b1, eh, R_ba)
    depth_b = F0  # of A's closest point inside P_B
    if crossed.valid == 1:
        depth_b = -plane_distance(geom, sb, eh.pa)
    if depth_b > F0:
        # the edges have passed through each other (A's closest point inside P_B): the common
        # normal, out of A and into B, and the lines' overlap along it, capped by the depth of
        # A's point in P_B and, when B's point is inside P_A, by its depth there (a point's depth
        # bounds the pair's penetration depth)
        n_b = crossed.n
        depth = wp.min(wp.dot(eh.pa - eh.pb, n_b), depth_b)
        if h.sep < F0:
            depth = wp.min(depth, -h.sep)
        out.delta = gap + depth
        out.n = wp.quat_rotate(qb, n_b)
        out.c = wp.quat_rotate(qb, HALF * (eh.pa + ra * n_b + eh.pb - rb * n_b)) + xb
    else:
        n_a = h.normal
        if h.sep < F0 and wp.dot(wp.quat_rotate_inv(R_ba, n_a), crossed.out_b) >= F0:
            return out  # B's edge b inside P_A faces away from A along n: a back edge pushed in
        out.delta = gap - h.sep
        out.n = wp.quat_rotate(qa, n_a)
        out.c = wp.quat_rotate(qa, HALF * (h.point + ra * n_a + p - rb * n_a)) + xa
    if out.delta <= F0:
        return out
    grad = edge_end_weight(a0, a1, b0, b1, blend)
    out.weight = grad.value
    out.rstar = wp.sqrt(ra * rb)
    out.valid = int(out.weight > F0)
    if out.weight > F0 and out.weight < F1:
        g0 = wp.quat_rotate(qb, grad.a0)
        g1 = wp.quat_rotate(qb, grad.a1)
        g2 = wp.quat_rotate(qb, grad.b0)
        g3 = wp.quat_rotate(qb, grad.b1)
        xab = xb - xa  # A's edge ends about A's centre: rotate(qb, a) + xb - xa
        out.dw_xa = g0 + g1
        out.dw_ta = wp.cross(wp.quat_rotate(qb, a0) + xab, g0) + wp.cross(wp.quat_rotate(qb, a1) + xab, g1)
        out.dw_xb = g2 + g3
        out.dw_tb = wp.cross(wp.quat_rotate(qb, b0), g2) + wp.cross(wp.quat_rotate(qb, b1), g3)
    return out


@wp.func
def vertex_sub_contact(geom: ShapeGeometry, sv: int, sp: int, kv: int, R_vp: wp.quatd, t_vp: wp.vec3d,
                       R_pv: wp.quatd, qv: wp.quatd, qp: wp.quatd, xp: wp.vec3d, blend: wp.float64,
                       hint: int) -> SubGeometry:
    """Vertex kv of shape sv (the vertex body V) against the base polyhedron of shape sp (body P);
    R_vp, t_vp map V's frame into P's, R_pv back; hint: a guess of the closest feature on P (last
    step's, or NO_HINT), which saves the search when right (vertex_vs_polyhedron_hinted). Returns n
    from V toward P (world), the weight w = 1 − ramp(m/blend) from V's support margin m, and w's
    exact gradient, V in the A slots (U = w(m) φ: the generalised force of the weight is −φ ∇w)."""
    out = no_sub_contact(hint)
    rv = geom.radius[sv]
    rp = geom.radius[sp]
    gap = rv + rp
    vb = geom.vert[geom.vert_start[sv] + kv]
    p = wp.quat_rotate(R_vp, vb) + t_vp
    if wp.length(p) > bounding_reach(geom, sp, gap):
        return out
    h = vertex_vs_polyhedron_hinted(geom, sp, p, feature_tolerance(geom, sp), gap, hint)  # past gap: no contact
    out.hint = hint_of(h)
    out.delta = gap - h.sep
    if out.delta <= F0:
        return out
    n_p = -h.normal
    sm = support_margin(geom, sv, kv, wp.quat_rotate(R_pv, n_p))
    inv_blend = F1 / blend  # products, not divisions: the slope is mostly an exact zero (geometry.unit)
    out.weight = F1 - ramp(sm.value * inv_blend)
    out.rstar = rv
    out.n = wp.quat_rotate(qp, n_p)
    out.c = wp.quat_rotate(qp, HALF * (p + rv * n_p + h.point - rp * n_p)) + xp
    out.valid = int(out.weight > F0)
    slope = ramp_slope(sm.value * inv_blend) * inv_blend  # -dw/dm
    if slope > F0:
        e = wp.vec3d(F0, F0, F0)
        if h.kind == KIND_EDGE:
            ev = geom.edge_v[geom.edge_start[sp] + h.feature]
            v0 = geom.vert_start[sp]
            e = wp.quat_rotate(qp, unit(geom.vert[v0 + ev[1]] - geom.vert[v0 + ev[0]]))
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


@wp.struct
class PairPose:
    """The two bodies of a pair (a = -1, b = -1 outside a pair list), their shapes, poses and frames."""

    a: int
    b: int
    sa: int
    sb: int
    xa: wp.vec3d
    qa: wp.quatd
    xb: wp.vec3d
    qb: wp.quatd
    fr: PairFrames


@wp.func
def pose_of(sa: int, sb: int, xa: wp.vec3d, qa: wp.quatd, xb: wp.vec3d, qb: wp.quatd) -> PairPose:
    out = PairPose()
    out.a = -1
    out.b = -1
    out.sa = sa
    out.sb = sb
    out.xa = xa
    out.qa = qa
    out.xb = xb
    out.qb = qb
    out.fr = pair_frames(xa, qa, xb, qb)
    return out


@wp.func
def pair_pose(bodies: Bodies, pairs: PairList, slot: int) -> PairPose:
    """Pose of the pair in this slot of the pair list."""
    a = slot / pairs.max_per_body
    b = pairs.other[slot]
    out = pose_of(bodies.shape[a], bodies.shape[b], bodies.x[a], bodies.q[a], bodies.x[b], bodies.q[b])
    out.a = a
    out.b = b
    return out


@wp.struct
class VertexSide:
    """Feature k < V_A + V_B of a pair as (vertex body V, polyhedron body P): vertex kv of shape sv
    against shape sp; R_vp, t_vp map V's frame into P's, R_pv back; on_a when V is A."""

    on_a: int
    sv: int
    sp: int
    kv: int
    R_vp: wp.quatd
    t_vp: wp.vec3d
    R_pv: wp.quatd
    qv: wp.quatd
    qp: wp.quatd
    xp: wp.vec3d


@wp.func
def side_of(on_a: int, sv: int, sp: int, kv: int, R_vp: wp.quatd, t_vp: wp.vec3d, R_pv: wp.quatd, qv: wp.quatd,
            qp: wp.quatd, xp: wp.vec3d) -> VertexSide:
    """A VertexSide from its fields."""
    out = VertexSide()
    out.on_a = on_a
    out.sv = sv
    out.sp = sp
    out.kv = kv
    out.R_vp = R_vp
    out.t_vp = t_vp
    out.R_pv = R_pv
    out.qv = qv
    out.qp = qp
    out.xp = xp
    return out


@wp.func
def vertex_side(geom: ShapeGeometry, p: PairPose, k: int) -> VertexSide:
    """Vertex k of A against P_B (k < V_A), or vertex k - V_A of B against P_A."""
    nva = geom.vert_count[p.sa]
    if k < nva:
        return side_of(1, p.sa, p.sb, k, p.fr.R_ab, p.fr.t_ab, p.fr.R_ba, p.qa, p.qb, p.xb)
    return side_of(0, p.sb, p.sa, k - nva, p.fr.R_ba, p.fr.t_ba, p.fr.R_ab, p.qb, p.qa, p.xa)


@wp.func
def vertex_point(geom: ShapeGeometry, v: VertexSide) -> wp.vec3d:
    """The vertex of V in P's frame [m]."""
    return wp.quat_rotate(v.R_vp, geom.vert[geom.vert_start[v.sv] + v.kv]) + v.t_vp


@wp.func
def vertex_feature(geom: ShapeGeometry, p: PairPose, k: int, blend: wp.float64, hint: int) -> SubGeometry:
    """Feature k < V_A + V_B: vertex k of A against P_B, or vertex k - V_A of B against P_A (hint:
    see vertex_sub_contact)."""
    v = vertex_side(geom, p, k)
    out = vertex_sub_contact(geom, v.sv, v.sp, v.kv, v.R_vp, v.t_vp, v.R_pv, v.qv, v.qp, v.xp, blend, hint)
    if v.on_a == 0:
        out.n = -out.n  # the vertex is B's: A -> B is from the polyhedron to the vertex
        dw_x = out.dw_xa  # V is B here: swap the gradient slots
        dw_t = out.dw_ta
        out.dw_xa = out.dw_xb
        out.dw_ta = out.dw_tb
        out.dw_xb = dw_x
        out.dw_tb = dw_t
    return out


@wp.func
def edge_feature(geom: ShapeGeometry, p: PairPose, k: int, blend: wp.float64, hint: int) -> SubGeometry:
    """Feature k >= V_A + V_B: edge pair (ea, eb) = divmod(k - V_A - V_B, E_B), by its crossing
    point (hint: see edge_sub_contact)."""
    sa = p.sa
    sb = p.sb
    neb = geom.edge_count[sb]
    ke = k - geom.vert_count[sa] - geom.vert_count[sb]
    ea = ke / neb
    eb = ke - ea * neb
    eva = geom.edge_v[geom.edge_start[sa] + ea]
    va0 = geom.vert_start[sa]
    a0 = wp.quat_rotate(p.fr.R_ab, geom.vert[va0 + eva[0]]) + p.fr.t_ab
    a1 = wp.quat_rotate(p.fr.R_ab, geom.vert[va0 + eva[1]]) + p.fr.t_ab
    return edge_sub_contact(geom, sa, sb, ea, eb, a0, a1, p.fr.R_ba, p.fr.t_ba, p.xa, p.qa, p.xb, p.qb, blend, hint)


@wp.func
def feature_of_pose(geom: ShapeGeometry, p: PairPose, k: int, blend: wp.float64) -> SubGeometry:
    """Sub-contact k of the pair: k < V_A vertex k of A against P_B; k < V_A + V_B a vertex of B
    against P_A; else an edge pair (edge of A, edge of B)."""
    if k < geom.vert_count[p.sa] + geom.vert_count[p.sb]:
        return vertex_feature(geom, p, k, blend, NO_HINT)
    return edge_feature(geom, p, k, blend, NO_HINT)


@wp.func
def sub_contact(geom: ShapeGeometry, sa: int, sb: int, k: int, xa: wp.vec3d, qa: wp.quatd, xb: wp.vec3d,
                qb: wp.quatd, blend: wp.float64) -> SubGeometry:
    """Sub-contact k of shapes (sa, sb) at poses (xa, qa), (xb, qb) (world frame)."""
    return feature_of_pose(geom, pose_of(sa, sb, xa, qa, xb, qb), k, blend)


@wp.func
def hertz_stiffness(law: ContactLaw, mp: int, g: SubGeometry) -> wp.float64:
    """Weighted Hertz stiffness w k_n = w 4/3 E* sqrt(R*) of a sub-contact [N/m^1.5]."""
    return g.weight * FOUR_THIRDS * law.estar[mp] * wp.sqrt(g.rstar)


@wp.func
def elastic_energy(law: ContactLaw, mp: int, g: SubGeometry) -> wp.float64:
    """Weighted Hertz energy w · 2/5 k_n δ^2.5 of a touching sub-contact [J]."""
    return TWO_FIFTHS * hertz_stiffness(law, mp, g) * g.delta * g.delta * wp.sqrt(g.delta)


@wp.func
def spring_energy(law: ContactLaw, mp: int, g: SubGeometry, slip: wp.vec3d) -> wp.float64:
    """Energy 2/5 k_s |δ_s|^2.5 of the tangential spring, k_s = r_sn w k_n [J]."""
    sl = wp.length(slip)
    return TWO_FIFTHS * law.rsn[mp] * hertz_stiffness(law, mp, g) * sl * sl * wp.sqrt(sl)


@wp.func
def previous_entry(hist_in: History, hist_out: History, e: int) -> int:
    """Vertex-family entry of last step's list (hist_in) with entry e's pair slot and feature, -1
    if it was not listed: looked up first at index e (the same entry, in both sides of a kept
    list), then among the slot's vertex entries. It holds the spring δ_s and the feature hint."""
    slot = hist_out.slot[e]
    feature = hist_out.feature[e]
    start = hist_in.v_start[slot]
    count = hist_in.v_count[slot]
    if e >= start and e < start + count:
        if hist_in.feature[e] == feature:
            return e
    for m in range(count):
        if hist_in.feature[start + m] == feature:
            return start + m
    return -1


@wp.func
def previous_edge_entry(hist_in: History, slot: int, feature: int) -> int:
    """Edge-family entry of last step's list (hist_in) with this pair slot and feature, -1 if
    none: a walk along the pair's list (a pair has a few edge entries)."""
    e = hist_in.e_head[slot]
    while e >= 0:
        if hist_in.feature[e] == feature:
            return e
        e = hist_in.e_next[e - hist_in.v_cap]
    return -1


@wp.func
def hertz_force(law: ContactLaw, mp: int, m_eff: wp.float64, k_pair: wp.float64, g: SubGeometry,
                v_rel: wp.vec3d, slip_old: wp.vec3d) -> SubForce:
    """Force on B of one sub-contact (v_rel = velocity of B minus A at the contact point).

    Damping: C_i = β w k_i (m*/K)^(2/5) with K the pair's total w k over its sub-contacts (last
    step's), so n parallel sub-contacts damp like one contact of stiffness K (restitution holds
    for a resting face as for a vertex)."""
    out = SubForce()
    kn = hertz_stiffness(law, mp, g)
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
    return out


@wp.func
def material_pair(bodies: Bodies, law: ContactLaw, p: PairPose) -> int:
    """Row-major index of the pair's materials in the ContactLaw tables."""
    return bodies.material[p.a] * law.n_mat + bodies.material[p.b]


@wp.func
def entry_pose(bodies: Bodies, pairs: PairList, hist: History, e: int) -> PairPose:
    """Pose of the pair that owns pool entry e."""
    return pair_pose(bodies, pairs, hist.slot[e])


@wp.func
def add_entry_force(bodies: Bodies, law: ContactLaw, p: PairPose, g: SubGeometry, hist_in: History,
                    hist_out: History, e: int, prev: int):
    """Sub-contact g of pool entry e, if it touches: its force and torque on both bodies by atomics
    (summed over the warp per body first, accumulate.add_wrench), its spring δ_s into the entry
    (from last step's entry prev, previous_entry; zero if it does not touch: the vertex family is
    kept over steps), its stiffness into the pair's sum. The elastic part is −∇(w φ): w times the
    Hertz force plus φ times minus the weight's gradient."""
    if g.valid == 0:
        hist_out.slip[e] = wp.vec3d(F0, F0, F0)
        return
    slot = hist_out.slot[e]
    mp = material_pair(bodies, law, p)
    m_eff = wp.float64(1.0) / (bodies.inv_mass[p.a] + bodies.inv_mass[p.b])
    c = g.c
    ra = c - p.xa
    rb = c - p.xb
    v_rel = (bodies.v[p.b] + wp.cross(bodies.w[p.b], rb)) - (bodies.v[p.a] + wp.cross(bodies.w[p.a], ra))
    slip_old = wp.vec3d(F0, F0, F0)
    if prev >= 0:
        slip_old = hist_in.slip[prev]
    sf = hertz_force(law, mp, m_eff, hist_in.stiff[slot], g, v_rel, slip_old)
    f = sf.f_visc + sf.f_el * g.n
    phi = TWO_FIFTHS * sf.f_el * g.delta / g.weight  # unweighted Hertz energy 2/5 k_n δ^2.5
    add_wrench(bodies.f, bodies.t, p.b, f - phi * g.dw_xb, wp.cross(rb, f) - phi * g.dw_tb)
    add_wrench(bodies.f, bodies.t, p.a, -f - phi * g.dw_xa, -wp.cross(ra, f) - phi * g.dw_ta)
    hist_out.slip[e] = sf.slip
    add_scalar(hist_out.stiff, slot, hertz_stiffness(law, mp, g))


def entry_force_kernel(vertex: bool):
    """The force kernel of one family of listed sub-contacts: vertex sub-contacts (the screened
    entries below v_cap) or edge pairs (the rest), `workers` threads each taking every workers-th
    entry: a fixed launch whatever the count (capturable; on a GPU one wave, launching.wave; one
    thread on the CPU). Only that family's path is compiled in (ptxas sm_90: vertex 160
    registers, edge 238). No register cap: with the feature hint, the H100 (1e5-body settled
    pile, e49af4e, 154 registers then) ran the vertex kernel in 0.661 ms uncapped against 0.690 at
    128 (its cap from 7cbc1e5 on, when it measured faster), 0.828 at 80 and 0.915 at 64; the edge
    kernel in 0.260 uncapped against 0.302 at 128 and 0.457 at 80
    (benchmarks/results/h100_e49af4e_vs_e59bde5.json); in 128-thread blocks (12 warps per SM) the
    edge kernel capped at 168 registers was no faster than uncapped in 256-thread blocks (8 warps)
    (benchmarks/results/h100_session15.json).
    The edge kernel also empties last step's edge lists (hist_in's heads), which the next step
    writes: the planes pass before it was their last reader."""

    @wp.kernel(name="vertex_contact_forces" if vertex else "edge_contact_forces")
    def entry_forces(geom: ShapeGeometry, bodies: Bodies, law: ContactLaw, pairs: PairList, hist_in: History,
                     hist_out: History, halt: wp.array(dtype=wp.int32), workers: int):
        if halt[0] != 0:  # a captured block's step after the skin trigger (contact_candidates.begin_step)
            return
        j = wp.tid()
        n = wp.min(hist_out.used[2], hist_out.v_cap)
        if wp.static(not vertex):
            # last step's edge lists emptied (the next step's side: every head is empty at a step's
            # start), by the slots their entries were pushed to (a rebuild's carry rewrites those)
            k = wp.tid()
            while k < wp.min(hist_in.used[1], hist_in.slot.shape[0] - hist_in.v_cap):
                hist_in.e_head[hist_in.slot[hist_in.v_cap + k]] = -1
                k += workers
            j = hist_out.v_cap + wp.tid()
            n = hist_out.v_cap + wp.min(hist_out.used[1], hist_out.slot.shape[0] - hist_out.v_cap)
        while j < n:
            e = j
            prev = int(-1)
            hint = NO_HINT
            if wp.static(vertex):
                e = hist_out.screened[j]
                prev = hist_out.screened_prev[j]  # both found by the screen
                hint = hist_out.screened_hint[j]
            else:
                prev = hist_out.e_prev[e - hist_out.v_cap]  # found by the planes pass
                if prev >= 0:
                    hint = hist_in.hint[prev]
            p = entry_pose(bodies, pairs, hist_out, e)
            if wp.static(vertex):
                g = vertex_feature(geom, p, hist_out.feature[e], law.blend, hint)
            else:
                g = edge_feature(geom, p, hist_out.feature[e], law.blend, hint)
            hist_out.hint[e] = g.hint
            add_entry_force(bodies, law, p, g, hist_in, hist_out, e, prev)
            j += workers

    return entry_forces


vertex_contact_forces = entry_force_kernel(True)
edge_contact_forces = entry_force_kernel(False)


@wp.struct
class PairSums:
    """A pair's diagnostics as its entries are summed (Diagnostics, per slot)."""

    count: int
    depth: wp.float64
    normal: wp.vec3d
    energy: wp.float64


@wp.func
def add_entry_sums(geom: ShapeGeometry, law: ContactLaw, p: PairPose, mp: int, hist: History, e: int,
                   sums: PairSums) -> PairSums:
    """sums with pool entry e's sub-contact added, if it touches."""
    out = sums
    g = feature_of_pose(geom, p, hist.feature[e], law.blend)
    if g.valid == 1:
        out.count += 1
        out.energy += elastic_energy(law, mp, g) + spring_energy(law, mp, g, hist.slip[e])
        if g.delta > out.depth:
            out.depth = g.delta
            out.normal = g.n
    return out


@wp.func
def pair_diagnostics(geom: ShapeGeometry, bodies: Bodies, law: ContactLaw, pairs: PairList, hist: History,
                     slot: int, diag: Diagnostics):
    """A pair's vertex entries (a range), then its edge entries (a list)."""
    p = pair_pose(bodies, pairs, slot)
    mp = material_pair(bodies, law, p)
    sums = PairSums()
    sums.count = 0
    sums.depth = F0
    sums.normal = wp.vec3d(F0, F0, F0)
    sums.energy = F0
    for m in range(hist.v_count[slot]):
        sums = add_entry_sums(geom, law, p, mp, hist, hist.v_start[slot] + m, sums)
    e = hist.e_head[slot]
    while e >= 0:
        sums = add_entry_sums(geom, law, p, mp, hist, e, sums)
        e = hist.e_next[e - hist.v_cap]
    diag.count[slot] = sums.count
    diag.depth[slot] = sums.depth
    diag.normal[slot] = sums.normal
    diag.energy[slot] = sums.energy


@wp.kernel
def contact_diagnostics(geom: ShapeGeometry, bodies: Bodies, law: ContactLaw, pairs: PairList, touching: SlotList,
                        hist: History, diag: Diagnostics, workers: int):
    """Pairs kept by the cull, after the force pass (same poses): sub-contacts touching, the deepest
    overlap and its normal, the elastic energy of the pair's springs (workers: as vertex_contact_forces)."""
    i = wp.tid()
    while i < touching.n[0]:
        pair_diagnostics(geom, bodies, law, pairs, hist, touching.slot[i], diag)
        i += workers
