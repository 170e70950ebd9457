"""Narrow phase between two dilated convex polyhedra: separating-axis filter and closest features.

Sub-contact scheme (SPEC §3, spheropolyhedra style), all in the frame of one body:
- vertex of A against the whole base polyhedron P_B: its closest feature (face, edge or vertex of
  P_B) gives one sub-contact; inside P_B (deep overlap) the least-penetrated face is taken, so the
  force stays finite and points out of B;
- edge of A against edge of B where the closest points are strictly interior to both edges and
  the edges are not parallel (edge_vs_edge); contact.edge_sub_contact measures the crossing point
  on B's edge against P_A.
A flat face resting on a face thus carries one sub-contact per vertex in range (a manifold).
Deep overlap of two edges that have passed through each other: crossed_normal (their common
normal, out of A) with plane_distance (depth of a point inside a base polyhedron).
"""
import warp as wp

from .geometry import F0, F1, HALF, ShapeGeometry, bit_walk, bit_walk_next, closest_on_segment, point_in_face, unit

wp.set_module_options({"enable_backward": False})

KIND_FACE = wp.constant(0)
KIND_EDGE = wp.constant(1)
KIND_VERTEX = wp.constant(2)


@wp.struct
class VertexHit:
    """Closest feature of a base polyhedron to a point p (frame of that polyhedron)."""

    sep: wp.float64  # signed distance from P to p [m], negative inside P
    normal: wp.vec3d  # unit vector from P toward p
    point: wp.vec3d  # closest point on the surface of P [m]
    kind: int  # KIND_FACE | KIND_EDGE | KIND_VERTEX
    feature: int  # local index of that face, edge or vertex


@wp.func
def vertex_vs_polyhedron(g: ShapeGeometry, shape: int, p: wp.vec3d, tol: wp.float64, cutoff: wp.float64) -> VertexHit:
    """Closest feature of shape's base polyhedron to point p (shape's body frame). A point more
    than cutoff outside a face plane returns at once with that plane distance as sep (a lower
    bound of its distance: a caller that needs no more than "farther than cutoff")."""
    hit = VertexHit()
    f0 = g.face_start[shape]
    nf = g.face_count[shape]
    best_s = wp.float64(-1.0e300)
    best_f = int(0)
    found_face = int(-1)
    face_s = wp.float64(1.0e300)
    facing = wp.uint64(0)  # faces f < 64 with p outside their plane (unused past 64 faces)
    bit = wp.uint64(1)  # of face f (zero past 64)
    for f in range(nf):
        s = wp.dot(g.face_normal[f0 + f], p) - g.face_offset[f0 + f]
        if s > F0:
            facing = facing | bit
        bit = bit << wp.uint64(1)
        if s > cutoff:
            hit.sep = s
            hit.normal = g.face_normal[f0 + f]
            hit.point = p - s * hit.normal
            hit.kind = KIND_FACE
            hit.feature = f
            return hit
        if s > best_s:
            best_s = s
            best_f = f
        if s >= F0 and s < face_s:
            if point_in_face(g, shape, f, p, tol):
                face_s = s
                found_face = f
    if best_s <= F0:
        # inside P: push out through the least-penetrated face
        n = g.face_normal[f0 + best_f]
        hit.sep = best_s
        hit.normal = n
        hit.point = p - best_s * n
        hit.kind = KIND_FACE
        hit.feature = best_f
        return hit
    if found_face >= 0:
        n = g.face_normal[f0 + found_face]
        hit.sep = face_s
        hit.normal = n
        hit.point = p - face_s * n
        hit.kind = KIND_FACE
        hit.feature = found_face
        return hit
    # outside every face prism: the closest point is on an edge or at a vertex, of a face whose
    # plane p is outside (p − q lies in the normal cone at q: some face there has n·(p − q) > 0)
    e0 = g.edge_start[shape]
    v0 = g.vert_start[shape]
    best_d = wp.float64(1.0e300)
    best_q = p
    best_t = F0
    best_e = int(0)
    for e in range(g.edge_count[shape]):
        if nf <= 64 and (facing & g.edge_face_bits[e0 + e]) == wp.uint64(0):
            continue
        ev = g.edge_v[e0 + e]
        a = g.vert[v0 + ev[0]]
        b = g.vert[v0 + ev[1]]
        t = closest_on_segment(p, a, b)
        q = a + t * (b - a)
        d = wp.length(p - q)
        if d < best_d:
            best_d = d
            best_q = q
            best_t = t
            best_e = e
    hit.sep = best_d
    hit.normal = (p - best_q) * (F1 / wp.max(best_d, wp.float64(1.0e-300)))  # see geometry.unit
    hit.point = best_q
    hit.kind = KIND_EDGE
    hit.feature = best_e
    if best_t <= F0 or best_t >= F1:
        hit.kind = KIND_VERTEX
        ev = g.edge_v[e0 + best_e]
        hit.feature = ev[0]
        if best_t >= F1:
            hit.feature = ev[1]
    return hit


NO_HINT = wp.constant(-1)
# added to a hint that hinted_hit has found right for this very point (the vertex screen, for the
# force kernel): its region tests are skipped, the hit computed as they would have let it be
HINT_CHECKED = wp.constant(1 << 30)


@wp.func
def plain_hint(hint: int) -> int:
    """The hint without its HINT_CHECKED mark (what is stored for the next step, whose points differ)."""
    if hint >= HINT_CHECKED:
        return hint - HINT_CHECKED
    return hint


@wp.func
def feature_tolerance(g: ShapeGeometry, shape: int) -> wp.float64:
    """The tolerance of a closest-feature search on the shape's base polyhedron (tol of
    vertex_vs_polyhedron and hinted_hit): 1e-9 of its bounding radius [m]."""
    return wp.float64(1.0e-9) * g.bound[shape]


@wp.func
def hint_of(h: VertexHit) -> int:
    """The closest feature of a hit as one int: 4 × feature + kind (vertex_vs_polyhedron_hinted)."""
    return 4 * h.feature + h.kind


@wp.func
def hinted_hit(g: ShapeGeometry, shape: int, p: wp.vec3d, tol: wp.float64, hint: int) -> VertexHit:
    """The hinted feature (hint_of) as p's closest feature of shape's base polyhedron, if p lies
    outside P, more than 4 tol from it, and inside that feature's Voronoi region by tol or more:
    then no other feature can be vertex_vs_polyhedron's answer (the regions are disjoint; the
    margin covers its tolerance), and the hit is what it would return (a vertex's point is the
    vertex itself, where the search gives a + 1·(b − a) from one of its edges). Else kind = -1.
    Any int is a safe hint: a wrong feature fails its region test. A hint + HINT_CHECKED skips the
    region tests: for a point whose hint passed them here already (same p, shape and tol)."""
    hit = VertexHit()
    hit.kind = -1
    if hint < 0:
        return hit
    checked = hint >= HINT_CHECKED
    hint = plain_hint(hint)
    kind = hint % 4
    f = hint / 4
    v0 = g.vert_start[shape]
    e0 = g.edge_start[shape]
    margin = wp.float64(4.0) * tol
    if kind == KIND_FACE:
        # the face's prism: outside its plane, inside every edge line of the face
        if f >= g.face_count[shape]:
            return hit
        fi = g.face_start[shape] + f
        s = wp.dot(g.face_normal[fi], p) - g.face_offset[fi]
        if not checked and (s <= margin or not point_in_face(g, shape, f, p, -tol)):
            return hit
        hit.sep = s
        hit.normal = g.face_normal[fi]
        hit.point = p - s * hit.normal
    elif kind == KIND_EDGE:
        # interior of the edge, and p - q in its normal cone: past the edge's line in both faces
        if f >= g.edge_count[shape]:
            return hit
        ev = g.edge_v[e0 + f]
        a = g.vert[v0 + ev[0]]
        b = g.vert[v0 + ev[1]]
        t = closest_on_segment(p, a, b)
        if not checked:
            length = wp.length(b - a)
            if t * length <= tol or (F1 - t) * length <= tol:
                return hit
            ef = g.edge_f[e0 + f]
            slots = g.edge_face_slot[e0 + f]
            f0 = g.face_start[shape]
            for side in range(2):
                k = g.face_vstart[f0 + ef[side]] + slots[side]
                if wp.dot(p, g.face_edge_normal[k]) - g.face_edge_offset[k] >= -tol:
                    return hit
        q = a + t * (b - a)
        d = wp.length(p - q)
        if not checked and d <= margin:
            return hit
        hit.sep = d
        hit.normal = (p - q) * (F1 / d)
        hit.point = q
    elif kind == KIND_VERTEX:
        # p - v in the vertex's normal cone: against every edge direction at v
        nv = g.vert_count[shape]
        if f >= nv or g.edge_count[shape] > 64:
            return hit
        v = g.vert[v0 + f]
        rel = p - v
        d = wp.length(rel)
        if not checked:
            if d <= margin:
                return hit
            dirs = g.vert_dir_start[shape] + f * nv
            w = bit_walk(g.vert_edges[v0 + f])
            while w.rest != wp.uint64(0):
                ev = g.edge_v[e0 + w.index]
                u = ev[0]
                if u == f:
                    u = ev[1]
                if wp.dot(rel, g.vert_dir[dirs + u]) >= -tol:
                    return hit
                w = bit_walk_next(w)
        hit.sep = d
        hit.normal = rel * (F1 / d)
        hit.point = v
    else:
        return hit
    hit.kind = kind
    hit.feature = f
    return hit


@wp.func
def vertex_vs_polyhedron_hinted(g: ShapeGeometry, shape: int, p: wp.vec3d, tol: wp.float64, cutoff: wp.float64,
                                hint: int) -> VertexHit:
    """vertex_vs_polyhedron, answered by the hinted feature alone when p lies well inside its
    region (hinted_hit): the feature found last step, for a vertex that moved little."""
    h = hinted_hit(g, shape, p, tol, hint)
    if h.kind >= 0:
        return h
    return vertex_vs_polyhedron(g, shape, p, tol, cutoff)


PARALLEL_SIN2 = 1.0e-10  # sin² of the angle below which edge_vs_edge takes two edges as parallel


@wp.struct
class EdgeHit:
    """Closest points of two segments when interior to both (same frame as the inputs)."""

    valid: int
    pa: wp.vec3d
    pb: wp.vec3d


@wp.func
def edge_vs_edge(a0: wp.vec3d, d1: wp.vec3d, b0: wp.vec3d, d2: wp.vec3d) -> EdgeHit:
    """Closest points of segments a = a0 + s d1 and b = b0 + t d2 (s, t in [0, 1]) if they are
    interior to both and the segments are not parallel (sin² of their angle above 1e-10); parallel
    pairs are left to the vertex sub-contacts."""
    hit = EdgeHit()
    hit.valid = 0
    r = a0 - b0
    aa = wp.dot(d1, d1)
    ee = wp.dot(d2, d2)
    bb = wp.dot(d1, d2)
    cc = wp.dot(d1, r)
    ff = wp.dot(d2, r)
    den = aa * ee - bb * bb
    if den <= wp.float64(PARALLEL_SIN2) * aa * ee:
        return hit
    # s = s_num / den and t = t_num / den, tested against (eps, 1 - eps) before dividing (den > 0):
    # most candidate pairs fail here
    s_num = bb * ff - cc * ee
    t_num = aa * ff - bb * cc
    lo = wp.float64(1.0e-9) * den
    hi = den - lo
    if s_num <= lo or s_num >= hi or t_num <= lo or t_num >= hi:
        return hit
    hit.valid = 1
    hit.pa = a0 + (s_num / den) * d1
    hit.pb = b0 + (t_num / den) * d2
    return hit


@wp.struct
class CrossingBounds:
    """edge_vs_edge's terms about the segments' midpoints and how far a bounded motion of A's edge
    can move them (crossing_bounds): the pair crosses only if |s_m| < half + ds and
    |t_m| < half + dt at every pose within the motion."""

    s_m: wp.float64  # s_num - den/2 = den (s - 1/2) [m^5]
    t_m: wp.float64  # t_num - den/2 = den (t - 1/2)
    den: wp.float64  # |d1|²|d2|² - (d1·d2)² [m^4]
    dden: wp.float64  # bound on |den' - den|
    half: wp.float64  # (den + dden)/2 plus the rounding of both evaluations
    ds: wp.float64  # bound on |s_m' - s_m|
    dt: wp.float64  # bound on |t_m' - t_m|


@wp.func
def crossing_bounds(a0: wp.vec3d, d1: wp.vec3d, b0: wp.vec3d, d2: wp.vec3d, shift: wp.float64,
                    turn: wp.float64) -> CrossingBounds:
    """CrossingBounds of segments a = a0 + s d1 and b = b0 + t d2 (same frame; b fixed) for
    every segment a' moved rigidly from a by at most `shift` [m] at each point and `turn` [rad] in
    direction: edge_vs_edge's interior test, widened by bounds on how far its terms can move.
    From the midpoints (r = a_mid - b_mid), edge_vs_edge's numerators are s_num = den/2 + s_m and
    t_num = den/2 + t_m with s_m = d1ᵀ M r, M = d2 d2ᵀ - |d2|² I, t_m = |d1|² (d2·r) - (d1·d2)(d1·r)
    and den = |d1|²|d2|² - (d1·d2)²; the pair crosses only if |s_m| < den/2 and |t_m| < den/2.
    A rigid motion keeps |d1|: d1' = d1 + e with
    |e| <= min(min(turn, 2) |d1|, 2 shift), and r' = r + g, |g| <= shift. With |M d1| = |d2| √den,
    |M r| = |d2| |d2 × r| and |M| = |d2|²:
    |Δs_m| <= |d2| √den |g| + |e| |d2| |d2 × r| + |d2|² |e||g|;
    |Δt_m| <= |d1| √den |g| + |e| (|r| + |g|)(|d1||d2| + |d1·d2|) (the first term: |d1|² d2 - (d1·d2) d1
    has length |d1| √den; the second: (d2·d1')(d1'·r') - (d2·d1)(d1·r'));
    |Δden| = |(d1'·d2)² - (d1·d2)²| <= |e||d2| (2|d1·d2| + |e||d2|), and <= 2|d2| √den |e| + |d2|² |e|².
    Parallel pairs are kept (den' may grow). A relative 1e-12 of each term's size covers the
    round-off of the two evaluations (this one and the exact test at the later pose)."""
    r = (a0 + HALF * d1) - (b0 + HALF * d2)
    aa = wp.dot(d1, d1)
    ee = wp.dot(d2, d2)
    bb = wp.dot(d1, d2)
    den = aa * ee - bb * bb
    s_m = bb * wp.dot(d2, r) - wp.dot(d1, r) * ee
    t_m = aa * wp.dot(d2, r) - bb * wp.dot(d1, r)
    l1 = wp.sqrt(aa)
    l2 = wp.sqrt(ee)
    lr = wp.length(r)
    root = wp.sqrt(wp.max(den, F0))
    g = shift
    e = wp.min(wp.min(turn, wp.float64(2.0)) * l1, wp.float64(2.0) * g)
    rounding = wp.float64(1.0e-12) * l1 * l2 * (l1 + l2) * (lr + l1 + l2)
    dden = e * l2 * wp.min(wp.float64(2.0) * wp.abs(bb) + e * l2, wp.float64(2.0) * root + e * l2)
    half = HALF * (den + dden) + rounding
    ds = l2 * root * g + e * l2 * wp.length(wp.cross(d2, r)) + ee * e * g
    dt = l1 * root * g + e * (lr + g) * (l1 * l2 + wp.abs(bb))
    out = CrossingBounds()
    out.s_m = s_m
    out.t_m = t_m
    out.den = den
    out.dden = dden
    out.half = half
    out.ds = ds
    out.dt = dt
    return out


@wp.func
def may_cross(c: CrossingBounds) -> bool:
    """The widened interior test of crossing_bounds."""
    return wp.abs(c.s_m) < c.half + c.ds and wp.abs(c.t_m) < c.half + c.dt


@wp.func
def edges_may_cross(a0: wp.vec3d, d1: wp.vec3d, b0: wp.vec3d, d2: wp.vec3d, shift: wp.float64,
                    turn: wp.float64) -> bool:
    """False only if edge_vs_edge(a0', d1', b0, d2) is invalid for every segment a' moved rigidly
    from a by at most `shift` [m] at each point and `turn` [rad] in direction (crossing_bounds)."""
    return may_cross(crossing_bounds(a0, d1, b0, d2, shift, turn))


@wp.func
def separated(g: ShapeGeometry, sa: int, sb: int, R_ab: wp.quatd, t_ab: wp.vec3d, gap: wp.float64) -> bool:
    """Separating-axis filter with early exit: True if some face plane of B has every vertex of A
    (A's frame mapped into B's by R_ab, t_ab) farther out than gap = r_A + r_B. The face normal is
    turned into A's frame once per face, so the inner loop is one dot product per vertex."""
    fb0 = g.face_start[sb]
    va0 = g.vert_start[sa]
    nva = g.vert_count[sa]
    R_ba = wp.quat_inverse(R_ab)
    for f in range(g.face_count[sb]):
        n = g.face_normal[fb0 + f]
        d = g.face_offset[fb0 + f] + gap - wp.dot(n, t_ab)
        n_a = wp.quat_rotate(R_ba, n)
        all_out = bool(True)
        for k in range(nva):
            if wp.dot(n_a, g.vert[va0 + k]) <= d:
                all_out = False
                break
        if all_out:
            return True
    return False


OUTSIDE_BITS = 64  # vertices per shape that get an outside bit (the rest are always candidates)


@wp.func
def bounding_reach(g: ShapeGeometry, shape: int, gap: wp.float64) -> wp.float64:
    """Circumradius of the shape's base polyhedron about its centre plus gap: nothing farther from
    the centre comes within gap of P [m]."""
    return g.bound[shape] - g.radius[shape] + gap


@wp.func
def out_of_reach(g: ShapeGeometry, sv: int, sp: int, R_pv: wp.quatd, t_vp: wp.vec3d, gap: wp.float64) -> wp.uint64:
    """Bit k set (k < OUTSIDE_BITS) when vertex k of sv is farther from sp's centre than the
    circumradius of P_sp plus gap (contact.vertex_sub_contact's first test), in sv's frame."""
    out = wp.uint64(0)
    v0 = g.vert_start[sv]
    c = -wp.quat_rotate(R_pv, t_vp)  # sp's centre in sv's frame
    reach = bounding_reach(g, sp, gap)
    bit = wp.uint64(1)
    for k in range(wp.min(g.vert_count[sv], OUTSIDE_BITS)):
        if wp.length(g.vert[v0 + k] - c) > reach:
            out = out | bit
        bit = bit << wp.uint64(1)
    return out


@wp.func
def beyond_face_plane(g: ShapeGeometry, sv: int, sp: int, f: int, R_pv: wp.quatd, t_vp: wp.vec3d,
                      gap: wp.float64) -> wp.uint64:
    """Bit k set (k < OUTSIDE_BITS) when vertex k of sv lies more than gap outside face plane f of
    sp (R_pv turns sp's frame into sv's, t_vp is sv's origin in sp's frame)."""
    fp = g.face_start[sp] + f
    n = g.face_normal[fp]
    d = g.face_offset[fp] + gap - wp.dot(n, t_vp)
    n_v = wp.quat_rotate(R_pv, n)
    v0 = g.vert_start[sv]
    out = wp.uint64(0)
    bit = wp.uint64(1)
    for k in range(wp.min(g.vert_count[sv], OUTSIDE_BITS)):
        if wp.dot(n_v, g.vert[v0 + k]) > d:
            out = out | bit
        bit = bit << wp.uint64(1)
    return out


@wp.func
def outside_bits(g: ShapeGeometry, sv: int, sp: int, R_vp: wp.quatd, t_vp: wp.vec3d, gap: wp.float64) -> wp.uint64:
    """Bit k set (k < OUTSIDE_BITS) when vertex k of shape sv lies more than gap outside some face
    plane of sp (R_vp, t_vp map sv's frame into sp's), or farther than the reach of sp's bounding
    sphere plus gap from its centre: such a vertex is farther than gap from P_sp. One register."""
    R_pv = wp.quat_inverse(R_vp)
    out = out_of_reach(g, sv, sp, R_pv, t_vp, gap)
    for f in range(g.face_count[sp]):
        out = out | beyond_face_plane(g, sv, sp, f, R_pv, t_vp, gap)
    return out


@wp.struct
class OutsideSets:
    """Features of one shape that lie more than the gap outside a face plane of another (bits)."""

    verts: wp.uint64  # vertices k < OUTSIDE_BITS: as outside_bits
    edges: wp.uint64  # edges e < 64 whose two ends are outside one same face plane


@wp.func
def outside_sets(g: ShapeGeometry, sv: int, sp: int, R_vp: wp.quatd, t_vp: wp.vec3d, gap: wp.float64) -> OutsideSets:
    """outside_bits of shape sv against sp, and the edges of sv lying wholly more than gap outside
    one face plane of sp (both ends outside it): farther than gap from P_sp. Registers only."""
    out = OutsideSets()
    v0 = g.vert_start[sv]
    R_pv = wp.quat_inverse(R_vp)
    out.verts = out_of_reach(g, sv, sp, R_pv, t_vp, gap)
    for f in range(g.face_count[sp]):
        beyond = beyond_face_plane(g, sv, sp, f, R_pv, t_vp, gap)
        if beyond != wp.uint64(0):
            out.verts = out.verts | beyond
            kept = wp.uint64(0)  # edges with an end inside the plane (or past the bits)
            bit = wp.uint64(1)  # of vertex k (a vertex past the bits has none: inside)
            for k in range(g.vert_count[sv]):
                if (beyond & bit) == wp.uint64(0):
                    kept = kept | g.vert_edges[v0 + k]
                bit = bit << wp.uint64(1)
            out.edges = out.edges | ~kept
    return out


@wp.struct
class CrossedNormal:
    valid: int  # 1 when edges a and b have passed through each other
    n: wp.vec3d  # their common normal, out of A and into B (B's frame)
    out_b: wp.vec3d  # sum of the normals of b's two faces (B's frame)


@wp.func
def plane_distance(geom: ShapeGeometry, shape: int, p: wp.vec3d) -> wp.float64:
    """max over the face planes of shape of n_f·p − d_f (shape's frame): negative inside the base
    polyhedron, minus the distance to its nearest face there [m]."""
    f0 = geom.face_start[shape]
    out = wp.float64(-1.0e300)
    for f in range(geom.face_count[shape]):
        out = wp.max(out, wp.dot(geom.face_normal[f0 + f], p) - geom.face_offset[f0 + f])
    return out


@wp.func
def beyond_a_plane(geom: ShapeGeometry, shape: int, p: wp.vec3d, margin: wp.float64) -> bool:
    """p (shape's frame) lies more than margin outside some face plane of the shape."""
    f0 = geom.face_start[shape]
    for f in range(geom.face_count[shape]):
        if wp.dot(geom.face_normal[f0 + f], p) - geom.face_offset[f0 + f] > margin:
            return True
    return False


@wp.func
def in_normal_cone(n: wp.vec3d, n1: wp.vec3d, n2: wp.vec3d) -> bool:
    """n lies in the normal cone of an edge with face normals n1, n2 (n ⊥ the edge)."""
    t = wp.cross(n1, n2)
    return wp.dot(wp.cross(n1, n), t) >= F0 and wp.dot(wp.cross(n, n2), t) >= F0 and wp.dot(n, n1 + n2) > F0


@wp.func
def crossed_normal(geom: ShapeGeometry, sa: int, sb: int, efa: wp.vec2i, eb: int, a0: wp.vec3d, a1: wp.vec3d,
                   b0: wp.vec3d, b1: wp.vec3d, eh: EdgeHit, R_ba: wp.quatd) -> CrossedNormal:
    """Edges a (faces efa of A) and b of B, ends in B's frame, closest points eh: the common normal
    n = ±unit(d_a × d_b) turned out of A. The edges have passed through each other when n lies in
    the normal cone of a, −n in that of b (the edges are a touching pair of the two polyhedra's
    Minkowski difference) and B's closest point lies behind A's along n, (p_b − p_a)·n < 0."""
    out = CrossedNormal()
    out.valid = 0
    fa0 = geom.face_start[sa]
    fb0 = geom.face_start[sb]
    efb = geom.edge_f[geom.edge_start[sb] + eb]
    na1 = wp.quat_rotate_inv(R_ba, geom.face_normal[fa0 + efa[0]])
    na2 = wp.quat_rotate_inv(R_ba, geom.face_normal[fa0 + efa[1]])
    n = unit(wp.cross(a1 - a0, b1 - b0))
    if wp.dot(n, na1 + na2) < F0:
        n = -n
    out.n = n
    mb1 = geom.face_normal[fb0 + efb[0]]
    mb2 = geom.face_normal[fb0 + efb[1]]
    out.out_b = mb1 + mb2
    if wp.dot(eh.pb - eh.pa, n) < F0 and in_normal_cone(n, na1, na2) and in_normal_cone(-n, mb1, mb2):
        out.valid = 1
    return out
