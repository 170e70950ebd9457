"""Contact forces between dilated polyhedra: one thread per potential pair (SPEC §3).

Per sub-contact (see narrow_phase): Hertz normal force with overlap-rate damping
``F_n = k_n δ^1.5 + C_n δ^0.5 δ̇`` (clamped ≥ 0), ``k_n = 4/3 E* sqrt(R*)``,
``C_n = damp · k_n^(3/5) m*^(2/5)`` where ``damp = β(e) v_cal^(-1/5)`` comes from the restitution
mapping on the host (dpdem_warp.materials); tangential spring ``F_s* = -k_s |δ_s|^0.5 δ_s``,
``k_s = r_sn k_n``, capped by Coulomb ``μ F_n`` (δ_s rescaled to the cap on slip).

Tangential history lives in a double-buffered pool: the pair thread reads its entries of the
previous step (``hist_in``), keyed by feature, and writes the surviving ones to ``hist_out``.
Forces are summed per pair in registers, then added to both bodies with atomics.
"""
import warp as wp

from .geometry import F0, HALF, ShapeGeometry, closest_on_segment, in_edge_cone, is_support_vertex
from .narrow_phase import KIND_EDGE, KIND_FACE, KIND_VERTEX, edge_vs_edge, separated, vertex_vs_polyhedron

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
    cone_tol: wp.float64  # angular tolerance of the edge normal-cone test [rad]
    support_tol: wp.float64  # relative tolerance of the vertex support test (× bounding radius)


@wp.struct
class PairList:
    """Potential pairs: body i owns slots i*max_per_body .. + count[i]-1; partner in other[]."""

    max_per_body: int
    count: wp.array(dtype=wp.int32)
    other: wp.array(dtype=wp.int32)
    bond: wp.array(dtype=wp.int32)  # bond index joining the pair, -1 if none


@wp.struct
class History:
    """One side of the double-buffered tangential-history pool."""

    start: wp.array(dtype=wp.int32)  # per pair slot: first entry in the pool
    count: wp.array(dtype=wp.int32)  # per pair slot: number of entries
    key: wp.array(dtype=wp.int32)  # feature key of the sub-contact
    slip: wp.array(dtype=wp.vec3d)  # tangential spring displacement δ_s, world frame [m]
    used: wp.array(dtype=wp.int32)  # [1] entries allocated this step


@wp.struct
class Diagnostics:
    """Optional per-slot narrow-phase output (tests, debugging); enabled when on == 1."""

    on: int
    count: wp.array(dtype=wp.int32)  # sub-contacts of the pair
    depth: wp.array(dtype=wp.float64)  # largest overlap δ [m]
    normal: wp.array(dtype=wp.vec3d)  # its normal, A -> B, world


@wp.struct
class SubForce:
    f: wp.vec3d  # force on B at the contact point, world [N]
    slip: wp.vec3d  # updated δ_s [m]


@wp.func
def find_slip(h: History, start: int, count: int, key: int) -> wp.vec3d:
    """Previous-step δ_s of the sub-contact with this key (zero if it is new)."""
    for k in range(count):
        if h.key[start + k] == key:
            return h.slip[start + k]
    return wp.vec3d(F0, F0, F0)


@wp.func
def hertz_force(
    law: ContactLaw, mp: int, m_eff: wp.float64, rstar: wp.float64, delta: wp.float64,
    n: wp.vec3d, v_rel: wp.vec3d, slip_old: wp.vec3d,
) -> SubForce:
    """Force on B of one sub-contact (n from A to B, v_rel = velocity of B minus A at the point)."""
    out = SubForce()
    kn = wp.float64(4.0 / 3.0) * law.estar[mp] * wp.sqrt(rstar)
    cn = law.damp[mp] * wp.pow(kn, wp.float64(0.6)) * wp.pow(m_eff, wp.float64(0.4))
    vn = wp.dot(v_rel, n)
    sq = wp.sqrt(delta)
    fn = wp.max(kn * delta * sq - cn * sq * vn, F0)
    # tangential spring: carry δ_s into the current tangent plane (keep its length), then add v_t dt
    s_len = wp.length(slip_old)
    slip = slip_old - wp.dot(slip_old, n) * n
    sl = wp.length(slip)
    if sl > F0:
        slip = slip * (s_len / sl)
    slip = slip + (v_rel - vn * n) * law.dt
    ks = law.rsn[mp] * kn
    sl = wp.length(slip)
    ft = -ks * wp.sqrt(sl) * slip
    ftl = ks * sl * wp.sqrt(sl)
    cap = law.mu[mp] * fn
    if ftl > cap:
        if ftl > F0:
            ft = ft * (cap / ftl)
            slip = slip * (wp.pow(cap / ks, wp.float64(2.0 / 3.0)) / sl)
        if cap <= F0:
            slip = wp.vec3d(F0, F0, F0)
    out.f = fn * n + ft
    out.slip = slip
    return out


@wp.kernel
def contact_forces(
    geom: ShapeGeometry,
    bodies: Bodies,
    law: ContactLaw,
    pairs: PairList,
    bond_intact: wp.array(dtype=wp.int32),
    hist_in: History,
    hist_out: History,
    errors: wp.array(dtype=wp.int32),
    diag: Diagnostics,
):
    slot = wp.tid()
    M = pairs.max_per_body
    a = slot / M
    hist_out.count[slot] = 0
    if diag.on == 1:
        diag.count[slot] = 0
        diag.depth[slot] = F0
    if slot - a * M >= pairs.count[a]:
        return
    bnd = pairs.bond[slot]
    if bnd >= 0:
        if bond_intact[bnd] > 0:
            return
    b = pairs.other[slot]
    sa = bodies.shape[a]
    sb = bodies.shape[b]
    xa = bodies.x[a]
    xb = bodies.x[b]
    if wp.length(xb - xa) > geom.bound[sa] + geom.bound[sb]:
        return
    qa = bodies.q[a]
    qb = bodies.q[b]
    ra = geom.radius[sa]
    rb = geom.radius[sb]
    gap = ra + rb
    R_ab = wp.quat_inverse(qb) * qa  # A frame -> B frame
    t_ab = wp.quat_rotate_inv(qb, xa - xb)
    R_ba = wp.quat_inverse(R_ab)
    t_ba = wp.quat_rotate_inv(qa, xb - xa)
    if separated(geom, sa, sb, R_ab, t_ab, gap):
        return
    if separated(geom, sb, sa, R_ba, t_ba, gap):
        return

    va = bodies.v[a]
    vb = bodies.v[b]
    wa = bodies.w[a]
    wb = bodies.w[b]
    m_eff = wp.float64(1.0) / (bodies.inv_mass[a] + bodies.inv_mass[b])
    mp = bodies.material[a] * law.n_mat + bodies.material[b]
    r_edge = F0
    if gap > F0:
        r_edge = ra * rb / gap
    face_tol = wp.float64(1.0e-9) * geom.bound[sb]
    h_start = hist_in.start[slot]
    h_count = hist_in.count[slot]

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
    overflow = int(0)

    va0 = geom.vert_start[sa]
    vb0 = geom.vert_start[sb]
    nva = geom.vert_count[sa]
    nvb = geom.vert_count[sb]
    base_a = geom.bound[sa] - ra
    base_b = geom.bound[sb] - rb

    # three feature families: 0 vertices of A vs P_B, 1 vertices of B vs P_A, 2 edges of A vs edges of B
    nea = geom.edge_count[sa]
    neb = geom.edge_count[sb]
    n_feat = nva + nvb + nea * neb
    for k in range(n_feat):
        valid = int(0)
        delta = F0
        n_w = wp.vec3d(F0, F0, F0)
        c_w = wp.vec3d(F0, F0, F0)
        rstar = r_edge
        key = k
        if k < nva:
            p = wp.quat_rotate(R_ab, geom.vert[va0 + k]) + t_ab
            if wp.length(p) <= base_b + gap:
                h = vertex_vs_polyhedron(geom, sb, p, face_tol)
                delta = gap - h.sep
                if delta > F0:
                    n_b = -h.normal
                    valid = 1
                    if h.kind == KIND_FACE:
                        rstar = ra
                    else:
                        if not is_support_vertex(geom, sa, k, wp.quat_rotate(R_ba, n_b), law.support_tol * geom.bound[sa]):
                            valid = 0
                    c_b = HALF * (p + ra * n_b + h.point - rb * n_b)
                    n_w = wp.quat_rotate(qb, n_b)
                    c_w = wp.quat_rotate(qb, c_b) + xb
        elif k < nva + nvb:
            kb = k - nva
            key = KEY_VB + kb
            p = wp.quat_rotate(R_ba, geom.vert[vb0 + kb]) + t_ba
            if wp.length(p) <= base_a + gap:
                h = vertex_vs_polyhedron(geom, sa, p, wp.float64(1.0e-9) * geom.bound[sa])
                delta = gap - h.sep
                if delta > F0 and h.kind != KIND_VERTEX:  # vertex-vertex is counted from A's side
                    n_a = h.normal
                    valid = 1
                    if h.kind == KIND_FACE:
                        rstar = rb
                    else:
                        if not is_support_vertex(geom, sb, kb, -wp.quat_rotate(R_ab, n_a), law.support_tol * geom.bound[sb]):
                            valid = 0
                    c_a = HALF * (h.point + ra * n_a + p - rb * n_a)
                    n_w = wp.quat_rotate(qa, n_a)
                    c_w = wp.quat_rotate(qa, c_a) + xa
        else:
            ke = k - nva - nvb
            ea = ke / neb
            eb = ke - ea * neb
            key = 2 * KEY_VB + ea * KEY_VB + eb
            eva = geom.edge_v[geom.edge_start[sa] + ea]
            a0 = wp.quat_rotate(R_ab, geom.vert[va0 + eva[0]]) + t_ab
            a1 = wp.quat_rotate(R_ab, geom.vert[va0 + eva[1]]) + t_ab
            tt = closest_on_segment(wp.vec3d(F0, F0, F0), a0, a1)
            if wp.length(a0 + tt * (a1 - a0)) <= base_b + gap:
                evb = geom.edge_v[geom.edge_start[sb] + eb]
                b0 = geom.vert[vb0 + evb[0]]
                b1 = geom.vert[vb0 + evb[1]]
                eh = edge_vs_edge(a0, a1, b0, b1)
                if eh.valid == 1:
                    efa = geom.edge_f[geom.edge_start[sa] + ea]
                    efb = geom.edge_f[geom.edge_start[sb] + eb]
                    fa0 = geom.face_start[sa]
                    fb0 = geom.face_start[sb]
                    na0 = wp.quat_rotate(R_ab, geom.face_normal[fa0 + efa[0]])
                    na1 = wp.quat_rotate(R_ab, geom.face_normal[fa0 + efa[1]])
                    n_b = wp.normalize(wp.cross(a1 - a0, b1 - b0))
                    if wp.dot(n_b, na0 + na1) < F0:
                        n_b = -n_b
                    sep = wp.dot(eh.pb - eh.pa, n_b)
                    delta = gap - sep
                    if delta > F0:
                        if in_edge_cone(na0, na1, n_b, law.cone_tol):
                            if in_edge_cone(geom.face_normal[fb0 + efb[0]], geom.face_normal[fb0 + efb[1]], -n_b, law.cone_tol):
                                valid = 1
                                c_b = HALF * (eh.pa + ra * n_b + eh.pb - rb * n_b)
                                n_w = wp.quat_rotate(qb, n_b)
                                c_w = wp.quat_rotate(qb, c_b) + xb
        if valid == 1:
            v_rel = (vb + wp.cross(wb, c_w - xb)) - (va + wp.cross(wa, c_w - xa))
            sf = hertz_force(law, mp, m_eff, rstar, delta, n_w, v_rel, find_slip(hist_in, h_start, h_count, key))
            fb = fb + sf.f
            tb = tb + wp.cross(c_w - xb, sf.f)
            fa = fa - sf.f
            ta = ta - wp.cross(c_w - xa, sf.f)
            if delta > best_depth:
                best_depth = delta
                best_n = n_w
            if nsub < MAX_SUB:
                keys[nsub] = key
                slip_x[nsub] = sf.slip[0]
                slip_y[nsub] = sf.slip[1]
                slip_z[nsub] = sf.slip[2]
                nsub += 1
            else:
                overflow = 1
    if overflow == 1:
        errors[ERR_SUB_OVERFLOW] = 1
    if diag.on == 1:
        diag.count[slot] = nsub
        diag.depth[slot] = best_depth
        diag.normal[slot] = best_n
    if nsub == 0:
        return
    wp.atomic_add(bodies.f, a, fa)
    wp.atomic_add(bodies.t, a, ta)
    wp.atomic_add(bodies.f, b, fb)
    wp.atomic_add(bodies.t, b, tb)
    base = wp.atomic_add(hist_out.used, 0, nsub)
    if base + nsub > hist_out.key.shape[0]:
        errors[ERR_POOL_OVERFLOW] = 1
        return
    hist_out.start[slot] = base
    hist_out.count[slot] = nsub
    for m in range(nsub):
        hist_out.key[base + m] = keys[m]
        hist_out.slip[base + m] = wp.vec3d(slip_x[m], slip_y[m], slip_z[m])
