"""Candidate sub-contacts of the pairs left by the cull (SPEC §3): per pair, the features that may
touch, listed for the per-feature force kernels (contact.vertex_contact_forces and
contact.edge_contact_forces). Features that cannot touch are dropped by exact tests: a vertex
with an outside bit (farther than the gap outside one face plane of the other body), an edge of B
whose two ends share an outside plane of A, edges out of the other body's bounding reach, and edge
pairs whose closest points are not interior to both edges (edge_vs_edge)."""
import warp as wp

from .contact import ERR_POOL_OVERFLOW, Bodies, History, PairList, PairPose, SlotList, pair_pose
from .geometry import F0, ShapeGeometry, closest_on_segment
from .narrow_phase import edge_vs_edge, outside_masks, vec_mask, vertex_mask

wp.set_module_options({"enable_backward": False})

EDGE_BITS = 64  # edges per shape whose candidacy is precomputed as bits (the rest: tested in the loop)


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


@wp.func
def vertex_candidates(geom: ShapeGeometry, s: int, mask: vec_mask) -> int:
    """Vertices of shape s with no outside bit."""
    n = int(0)
    for k in range(geom.vert_count[s]):
        if vertex_mask(mask, k) == wp.uint32(0):
            n += 1
    return n


@wp.func
def reserve(hist: History, family: int, n: int, cap: int, errors: wp.array(dtype=wp.int32)) -> wp.vec2i:
    """Reserve n entries of a family (base, number that fit); flags an overflow."""
    base = wp.atomic_add(hist.used, family, n)
    fit = wp.clamp(cap - base, 0, n)
    if fit < n:
        wp.atomic_or(errors, ERR_POOL_OVERFLOW, 1 << family)
    return wp.vec2i(base, fit)


@wp.func
def write_entry(hist: History, e: int, slot: int, k: int):
    hist.slot[e] = slot
    hist.feature[e] = k
    hist.slip[e] = wp.vec3d(F0, F0, F0)


EDGE_BUF = 32  # edge pairs of one pair kept in registers by the counting pass (more: a second pass)
vec_edge_buf = wp.types.vector(length=EDGE_BUF, dtype=wp.int32)


@wp.struct
class EdgePairs:
    n: int  # edge pairs that passed
    k: vec_edge_buf  # features of the first EDGE_BUF of them


@wp.func
def edge_pairs(geom: ShapeGeometry, p: PairPose, bits_a: wp.uint64, bits_b: wp.uint64, mask_b: vec_mask,
               reach_a: wp.float64, reach_b: wp.float64, hist: History, slot: int, base: int, fit: int) -> EdgePairs:
    """Edge pairs of candidate edges whose closest points are interior to both edges (edge_vs_edge,
    the first test of contact.edge_sub_contact; about 1 in 7 of the candidate pairs in a dense
    pile): counted and the first EDGE_BUF kept, or with base >= 0 the first `fit` written from
    entry base on."""
    sa = p.sa
    sb = p.sb
    nva = geom.vert_count[sa]
    nvb = geom.vert_count[sb]
    neb = geom.edge_count[sb]
    va0 = geom.vert_start[sa]
    vb0 = geom.vert_start[sb]
    out = EdgePairs()
    out.n = 0
    for ea in range(geom.edge_count[sa]):
        near_a = bool(False)
        if ea < EDGE_BITS:
            near_a = has_bit(bits_a, ea)
        else:
            near_a = a_edge_candidate(geom, sa, ea, p.fr.R_ab, p.fr.t_ab, reach_b)
        if near_a:
            eva = geom.edge_v[geom.edge_start[sa] + ea]
            a0 = wp.quat_rotate(p.fr.R_ab, geom.vert[va0 + eva[0]]) + p.fr.t_ab
            a1 = wp.quat_rotate(p.fr.R_ab, geom.vert[va0 + eva[1]]) + p.fr.t_ab
            for eb in range(neb):
                near_b = bool(False)
                if eb < EDGE_BITS:
                    near_b = has_bit(bits_b, eb)
                else:
                    near_b = b_edge_candidate(geom, sb, eb, mask_b, p.fr.t_ab, reach_a)
                if near_b:
                    evb = geom.edge_v[geom.edge_start[sb] + eb]
                    if edge_vs_edge(a0, a1, geom.vert[vb0 + evb[0]], geom.vert[vb0 + evb[1]]).valid == 1:
                        k = nva + nvb + ea * neb + eb
                        if base >= 0:
                            if out.n < fit:
                                write_entry(hist, base + out.n, slot, k)
                        elif out.n < EDGE_BUF:
                            out.k[out.n] = k
                        out.n += 1
    return out


@wp.func
def list_pair(geom: ShapeGeometry, bodies: Bodies, pairs: PairList, slot: int, hist: History,
              errors: wp.array(dtype=wp.int32)):
    p = pair_pose(bodies, pairs, slot)
    sa = p.sa
    sb = p.sb
    gap = geom.radius[sa] + geom.radius[sb]
    mask_a = outside_masks(geom, sa, sb, p.fr.R_ab, p.fr.t_ab, gap)
    mask_b = outside_masks(geom, sb, sa, p.fr.R_ba, p.fr.t_ba, gap)
    nva = geom.vert_count[sa]
    nvb = geom.vert_count[sb]
    reach_a = geom.bound[sa] - geom.radius[sa] + gap
    reach_b = geom.bound[sb] - geom.radius[sb] + gap
    bits_a = wp.uint64(0)
    for ea in range(wp.min(geom.edge_count[sa], EDGE_BITS)):
        if a_edge_candidate(geom, sa, ea, p.fr.R_ab, p.fr.t_ab, reach_b):
            bits_a = bits_a | (wp.uint64(1) << wp.uint64(ea))
    bits_b = wp.uint64(0)
    for eb in range(wp.min(geom.edge_count[sb], EDGE_BITS)):
        if b_edge_candidate(geom, sb, eb, mask_b, p.fr.t_ab, reach_a):
            bits_b = bits_b | (wp.uint64(1) << wp.uint64(eb))

    n_v = vertex_candidates(geom, sa, mask_a) + vertex_candidates(geom, sb, mask_b)
    v = reserve(hist, 0, n_v, hist.v_cap, errors)
    hist.v_start[slot] = v[0]
    hist.v_count[slot] = v[1]
    m = int(0)
    for k in range(nva + nvb):
        free = bool(False)
        if k < nva:
            free = vertex_mask(mask_a, k) == wp.uint32(0)
        else:
            free = vertex_mask(mask_b, k - nva) == wp.uint32(0)
        if free and m < v[1]:
            write_entry(hist, v[0] + m, slot, k)
            m += 1

    ep = edge_pairs(geom, p, bits_a, bits_b, mask_b, reach_a, reach_b, hist, slot, -1, 0)
    r = reserve(hist, 1, ep.n, hist.slot.shape[0] - hist.v_cap, errors)
    hist.e_start[slot] = hist.v_cap + r[0]
    hist.e_count[slot] = r[1]
    if ep.n <= EDGE_BUF:
        for m in range(r[1]):
            write_entry(hist, hist.v_cap + r[0] + m, slot, ep.k[m])
    else:
        edge_pairs(geom, p, bits_a, bits_b, mask_b, reach_a, reach_b, hist, slot, hist.v_cap + r[0], r[1])


# register cap: 214 -> 128 spills ~0.6 kB but doubles the resident threads (288 -> 512 per SM);
# measured on the H100, 1e5-body settled pile: 3.26 -> 2.55 ms
@wp.kernel(cuda_max_registers=128)
def list_sub_contacts(geom: ShapeGeometry, bodies: Bodies, pairs: PairList, touching: SlotList, hist: History,
                      errors: wp.array(dtype=wp.int32), workers: int):
    """Pairs kept by the cull (workers: as contact.vertex_contact_forces): their candidate features
    into this step's list (hist.used zeroed before); entries that do not fit are dropped and
    flagged (ERR_POOL_OVERFLOW)."""
    i = wp.tid()
    while i < touching.n[0]:
        list_pair(geom, bodies, pairs, touching.slot[i], hist, errors)
        i += workers
