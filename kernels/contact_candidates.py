"""Candidate sub-contacts of the pairs left by the cull (SPEC §3): per pair, the features that may
touch, listed for the per-feature force kernels (contact.vertex_contact_forces and
contact.edge_contact_forces). Features that cannot touch are dropped by exact tests: a vertex
with an outside bit (farther than the gap outside one face plane of the other body), an edge of B
whose two ends share an outside plane of A, edges out of the other body's bounding reach, and edge
pairs whose closest points are not interior to both edges (edge_vs_edge) or lie outside face
planes as planes_allow states: the exact pre-tests of contact.edge_sub_contact.

Five launches, so that no thread loops over all edge pairs of a pair (on a GPU the
pair-per-thread loop was the slowest part of the step): list_sub_contacts (thread per pair: vertex
candidates, candidate edges of both bodies, one work item per candidate edge of A),
list_may_cross (thread per item: its candidate edges of B that may cross it while the list is
kept), emit_edge_work (how each step tests those: kept as crossing pairs, or left to the count;
keep_pairs; then finish_edge_listing, one thread), count_edge_pairs (thread per live item:
edge_vs_edge against those; the crossing pairs queued after the kept ones) and
planes_edge_pairs (thread per crossing pair: edge_vs_edge and planes_allow, optionally in float32,
planes_float32; a pass takes the next
entry of the pool's edge family, is linked into its pair's list there and finds its spring of
last step along the pair's list of last step). A
pair's vertex entries are contiguous; its edge entries are a list (contact.History.e_head,
e_next), so that no pass over the pairs has to place them: before, the planes pass tallied each
pair's passes, a reserve pass gave each pair a range from its tally and a write pass put the
passes there.

list_sub_contacts, list_may_cross and emit_edge_work run only when the list is made
(collision.CollisionPipeline.list_contacts): the distance tests widened by the pair's list
margin, the interior test of the edge pairs (edges_may_cross) by how far A's edges may move in
B's frame before the list is made again (a_edge_motion); keep_vertex_list then copies the vertex
family to the other side of the history buffer. Every step runs the count (over no item when the
pairs are kept), the planes pass (exact tests) and screen_vertex_entries, which passes on the
listed vertex sub-contacts within the gap of every face plane and not found beyond it by their
hinted feature (and zeroes the pairs' stiffness sums and the bodies' forces for both force
kernels)."""
import warp as wp

from .accumulate import add_count
from .broad_phase import Motion, pair_margin
from .contact import (ERR_EDGE_FAMILY_BIT, ERR_EDGE_WORK_BIT, ERR_POOL_OVERFLOW, Bodies, History, PairList, PairPose,
                      SlotList, entry_pose, pair_pose, previous_edge_entry, previous_entry, vertex_point, vertex_side)
from .geometry import F0, HALF, ShapeGeometry, bit_walk, bit_walk_next, closest_on_segment, set_bits
from .planes_float32 import edge_pair_may_pass, pair_frame32, vertex_may_touch32
from .planes_widened import PairMotion, edge_pair_may_pass_within, pair_motion
from .narrow_phase import (HINT_CHECKED, NO_HINT, OUTSIDE_BITS, EdgeHit, beyond_a_plane, bounding_reach, edge_vs_edge,
                           edges_may_cross, feature_tolerance, hinted_hit, hint_of, outside_bits, outside_sets,
                           vertex_vs_polyhedron)

wp.set_module_options({"enable_backward": False})

EDGE_BITS = 64  # edges per shape whose candidacy is precomputed as bits (the rest: tested in the loop)


@wp.func
def edge_near(p0: wp.vec3d, p1: wp.vec3d, centre: wp.vec3d, reach: wp.float64) -> bool:
    """True if segment p0p1 comes within reach of centre (same frame)."""
    u = closest_on_segment(centre, p0, p1)
    return wp.length(p0 + u * (p1 - p0) - centre) <= reach


@wp.func
def edge_in_reach(geom: ShapeGeometry, shape: int, e: int, centre: wp.vec3d, reach: wp.float64) -> bool:
    """Edge e of the shape comes within reach of centre (the shape's frame): the other body's
    bounding reach, the candidate test of the edges past the bits."""
    ev = geom.edge_v[geom.edge_start[shape] + e]
    v0 = geom.vert_start[shape]
    return edge_near(geom.vert[v0 + ev[0]], geom.vert[v0 + ev[1]], centre, reach)


@wp.func
def has_bit(bits: wp.uint64, e: int) -> bool:
    return ((bits >> wp.uint64(e)) & wp.uint64(1)) != wp.uint64(0)


@wp.func
def free_count(n: int, out: wp.uint64) -> int:
    """Candidates among n vertices with outside bits out (vertices past OUTSIDE_BITS have none)."""
    c = int(0)
    bit = wp.uint64(1)
    for k in range(n):
        if (out & bit) == wp.uint64(0):
            c += 1
        bit = bit << wp.uint64(1)
    return c


@wp.func
def write_free(hist: History, slot: int, out: wp.uint64, n: int, k0: int, e: int, end: int) -> int:
    """Vertices k < n without an outside bit in out as entries (slot, k0 + k) from entry e on (up
    to end); returns the next entry."""
    bit = wp.uint64(1)
    m = e
    for k in range(n):
        if (out & bit) == wp.uint64(0) and m < end:
            write_entry(hist, m, slot, k0 + k)
            m += 1
        bit = bit << wp.uint64(1)
    return m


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


@wp.struct
class EdgeWork:
    """Work lists of the edge-pair tests: one item per (pair, candidate edge of A), so that the
    edge_vs_edge tests of a pair are spread over threads, and one entry per crossing (item, edge
    of B), so that the planes tests are too. Per item, may_cross holds B's edges that may cross
    it while the list is kept, and `live` the items that have any (EdgeListing holds what only
    the listing reads: the per-step kernels take this struct, whose parameters stay within 4 KB)."""

    slot: wp.array(dtype=wp.int32)  # per item: its pair slot
    edge: wp.array(dtype=wp.int32)  # per item: the edge ea of A
    n: wp.array(dtype=wp.int32)  # [1] items listed this step (zeroed before the listing)
    # per item: B's edges eb < EDGE_BITS that may cross A's edge while the list is kept
    may_cross: wp.array(dtype=wp.uint64)
    live: SlotList  # the live items the count tests each step (`slot`: item indices; none when kept)
    # per crossing pair: its item (`slot` holds item indices); [0, kept[0]) the kept pairs that may
    # cross, then this step's crossings from the count (n set to kept[0] by begin_step)
    crossing: SlotList
    cross_edge: wp.array(dtype=wp.int32)  # per crossing pair: the edge eb of B
    # per crossing pair (cross_edge's length): the edge-family entry it took last step, -1 if none (a
    # kept pair keeps its place while the list is kept, so the planes pass finds its spring there first)
    cross_entry: wp.array(dtype=wp.int32)
    kept: wp.array(dtype=wp.int32)  # [1] pairs that may cross kept as crossing pairs (0: the count tests them)


@wp.struct
class EdgeListing:
    """What the listing of the edge pairs keeps to itself: per pair slot B's candidate edges (bits,
    edges < EDGE_BITS), and the tally from which keep_pairs chooses how each step tests them ([3]:
    pairs that may cross, pairs crossing at the listing, pairs past EDGE_BITS that may cross; the
    live items are counted by work.live.n)."""

    near_b: wp.array(dtype=wp.uint64)
    tally: wp.array(dtype=wp.int32)


@wp.struct
class ListFlags:
    """Device flags of the sub-contact list (collision.CollisionPipeline.contact): `list_due`
    makes the list this step (raised by the motion check, a rebuild or a bond's hand-over),
    `keep_due` copies last step's list into this step's side first (raised by the listing), and
    `either` is their or, the one conditional node of a step that does neither."""

    list_due: wp.array(dtype=wp.int32)  # [1]
    keep_due: wp.array(dtype=wp.int32)  # [1]
    either: wp.array(dtype=wp.int32)  # [1]
    lists_made: wp.array(dtype=wp.int32)  # [1] listings so far


@wp.func
def a_edge_near(geom: ShapeGeometry, p: PairPose, ea: int, bits_a: wp.uint64, reach_b: wp.float64) -> bool:
    """Edge ea of A is a candidate: its bit, or the reach test beyond EDGE_BITS."""
    if ea < EDGE_BITS:
        return has_bit(bits_a, ea)
    return edge_in_reach(geom, p.sa, ea, p.fr.t_ba, reach_b)


@wp.func
def far_vertex_bits(geom: ShapeGeometry, sv: int, sp: int, R_vp: wp.quatd, t_vp: wp.vec3d, gap: wp.float64,
                    out: wp.uint64) -> wp.uint64:
    """`out` (outside_bits of sv against sp) with the bits of the other vertices k < OUTSIDE_BITS
    of sv that lie farther than gap from P_sp (narrow_phase.vertex_vs_polyhedron: their distance,
    or a plane's as its lower bound); R_vp, t_vp map sv's frame into sp's. With the pair's list
    margin in the gap, such a vertex cannot touch while the list is kept, so the screen need not
    test it each step: in the settled 1e4 pile 27 % of the listed vertex entries (CPU,
    docs/model-notes.md, thirtieth session)."""
    v0 = geom.vert_start[sv]
    tol = feature_tolerance(geom, sp)
    bit = wp.uint64(1)
    for k in range(wp.min(geom.vert_count[sv], OUTSIDE_BITS)):
        if (out & bit) == wp.uint64(0):
            q = wp.quat_rotate(R_vp, geom.vert[v0 + k]) + t_vp
            if vertex_vs_polyhedron(geom, sp, q, tol, gap).sep > gap:
                out = out | bit
        bit = bit << wp.uint64(1)
    return out


@wp.func
def list_pair(geom: ShapeGeometry, bodies: Bodies, pairs: PairList, slot: int, margins: wp.array(dtype=wp.float64),
              hist: History, work: EdgeWork, listing: EdgeListing, errors: wp.array(dtype=wp.int32)):
    """One pair: its vertex candidates into the pool (far_vertex_bits: not farther than the gap from
    the other body), its candidate edges of A into the edge-pair work list (items), those of B into
    listing.near_b; every test is a distance test widened by the pair's margin
    (broad_phase.pair_margin of the per-body `margins` [m]), so the lists hold while no point of
    either body moved half its own margin."""
    p = pair_pose(bodies, pairs, slot)
    sa = p.sa
    sb = p.sb
    gap = geom.radius[sa] + geom.radius[sb] + pair_margin(margins, p.a, p.b)
    nva = geom.vert_count[sa]
    nvb = geom.vert_count[sb]
    out_a = outside_bits(geom, sa, sb, p.fr.R_ab, p.fr.t_ab, gap)
    out_a = far_vertex_bits(geom, sa, sb, p.fr.R_ab, p.fr.t_ab, gap, out_a)
    ob = outside_sets(geom, sb, sa, p.fr.R_ba, p.fr.t_ba, gap)
    out_b = far_vertex_bits(geom, sb, sa, p.fr.R_ba, p.fr.t_ba, gap, ob.verts)
    nea = geom.edge_count[sa]
    reach_a = bounding_reach(geom, sa, gap)
    reach_b = bounding_reach(geom, sb, gap)
    bits_b = wp.uint64(0)  # B's candidate edges: not wholly outside a plane of A, within A's reach
    bit = wp.uint64(1)  # of edge eb (bits are walked with a running mask, see crossing_bits)
    for eb in range(wp.min(geom.edge_count[sb], EDGE_BITS)):
        if (ob.edges & bit) == wp.uint64(0) and edge_in_reach(geom, sb, eb, p.fr.t_ab, reach_a):
            bits_b = bits_b | bit
        bit = bit << wp.uint64(1)
    listing.near_b[slot] = bits_b
    bits_a = wp.uint64(0)
    n_a = int(0)
    if bits_b != wp.uint64(0) or geom.edge_count[sb] > EDGE_BITS:  # else no edge pair: no items
        bit = wp.uint64(1)  # of edge ea (zero past EDGE_BITS = 64)
        for ea in range(nea):
            if edge_in_reach(geom, sa, ea, p.fr.t_ba, reach_b):
                n_a += 1
                bits_a = bits_a | bit
            bit = bit << wp.uint64(1)

    v = reserve(hist, 0, free_count(nva, out_a) + free_count(nvb, out_b), hist.v_cap, errors)
    hist.v_start[slot] = v[0]
    hist.v_count[slot] = v[1]
    end = v[0] + v[1]
    write_free(hist, slot, out_b, nvb, nva, write_free(hist, slot, out_a, nva, 0, v[0], end), end)

    if n_a == 0:
        return
    base = wp.atomic_add(work.n, 0, n_a)
    fit = wp.clamp(work.slot.shape[0] - base, 0, n_a)
    if fit < n_a:
        wp.atomic_or(errors, ERR_POOL_OVERFLOW, ERR_EDGE_WORK_BIT)
    m = int(0)
    for ea in range(nea):
        if m < fit and a_edge_near(geom, p, ea, bits_a, reach_b):
            work.slot[base + m] = slot
            work.edge[base + m] = ea
            m += 1


@wp.struct
class EdgeItem:
    """An item of the edge-pair work list with its pair and A's edge in B's frame: from a0 by d."""

    slot: int
    ea: int
    p: PairPose
    a0: wp.vec3d
    d: wp.vec3d


@wp.func
def posed_edge_item(geom: ShapeGeometry, p: PairPose, slot: int, ea: int) -> EdgeItem:
    """The item of edge ea of A of the pair in this slot, at pose p (float64)."""
    out = EdgeItem()
    out.slot = slot
    out.ea = ea
    out.p = p
    sa = p.sa
    eva = geom.edge_v[geom.edge_start[sa] + ea]
    va0 = geom.vert_start[sa]
    out.a0 = wp.quat_rotate(p.fr.R_ab, geom.vert[va0 + eva[0]]) + p.fr.t_ab
    out.d = (wp.quat_rotate(p.fr.R_ab, geom.vert[va0 + eva[1]]) + p.fr.t_ab) - out.a0
    return out


@wp.func
def edge_item(geom: ShapeGeometry, bodies: Bodies, pairs: PairList, work: EdgeWork, i: int) -> EdgeItem:
    slot = work.slot[i]
    return posed_edge_item(geom, pair_pose(bodies, pairs, slot), slot, work.edge[i])


@wp.func
def b_edge_hit(geom: ShapeGeometry, it: EdgeItem, eb: int) -> EdgeHit:
    """edge_vs_edge of the item's edge of A and edge eb of B (B's frame)."""
    e = geom.edge_start[it.p.sb] + eb
    return edge_vs_edge(it.a0, it.d, geom.edge_origin[e], geom.edge_delta[e])


@wp.func
def planes_allow(geom: ShapeGeometry, it: EdgeItem, eh: EdgeHit) -> bool:
    """Not [B's point eh.pb more than the gap outside a face plane of A (then its distance to P_A
    exceeds the gap) while A's point eh.pa is outside a face plane of B (so the edges have not
    passed through each other)]."""
    sa = it.p.sa
    sb = it.p.sb
    gap = geom.radius[sa] + geom.radius[sb]
    if beyond_a_plane(geom, sa, wp.quat_rotate(it.p.fr.R_ba, eh.pb) + it.p.fr.t_ba, gap):
        return not beyond_a_plane(geom, sb, eh.pa, F0)
    return True


@wp.func
def a_edge_motion(geom: ShapeGeometry, motion: Motion, it: EdgeItem) -> PairMotion:
    """How far the item's edge of A may move in B's frame while the sub-contact list is kept
    (planes_widened.pair_motion): each body's points move less than half its margin (COM
    displacement + bound × rotation angle, broad_phase.check_motion), and `shift` covers the edge,
    out to its farther end from B's centre."""
    rho = wp.max(wp.length(it.a0), wp.length(it.a0 + it.d))  # B's frame: its centre at the origin
    return pair_motion(geom, it.p.sa, it.p.sb, rho, HALF * motion.margin[it.p.a], HALF * motion.margin[it.p.b])


@wp.func
def may_cross_bits(geom: ShapeGeometry, it: EdgeItem, near_b: wp.uint64, m: PairMotion) -> wp.uint64:
    """Bit eb set for the candidate edges eb < EDGE_BITS of B that may cross A's edge and pass the
    plane tests while the list is kept, A moved as m allows (planes_widened.edge_pair_may_pass_within:
    edges_may_cross, then the plane tests widened), walking only the set bits. The plane tests drop
    the pairs the planes pass would refuse at every step of the list (docs/model-notes.md,
    thirtieth session)."""
    out = wp.uint64(0)
    c = bit_walk(near_b)
    while c.rest != wp.uint64(0):
        if edge_pair_may_pass_within(geom, it.p, it.a0, it.d, c.index, m):
            out = out | c.mask
        c = bit_walk_next(c)
    return out


@wp.func
def far_in_reach(geom: ShapeGeometry, it: EdgeItem, eb: int, widening: wp.float64) -> bool:
    """Edge eb >= EDGE_BITS of B (no candidate bit) within A's bounding reach plus widening [m]."""
    sa = it.p.sa
    reach_a = bounding_reach(geom, sa, geom.radius[sa] + geom.radius[it.p.sb]) + widening
    return edge_in_reach(geom, it.p.sb, eb, it.p.fr.t_ab, reach_a)


@wp.func
def far_may_cross(geom: ShapeGeometry, it: EdgeItem, eb: int, m: PairMotion) -> bool:
    """Edge eb >= EDGE_BITS of B may come within A's bounding reach and cross A's edge, with A
    moved as m allows."""
    e = geom.edge_start[it.p.sb] + eb
    return far_in_reach(geom, it, eb, m.shift) and edges_may_cross(
        it.a0, it.d, geom.edge_origin[e], geom.edge_delta[e], m.shift, m.turn)


@wp.func
def crossing_bits(geom: ShapeGeometry, it: EdgeItem, bits: wp.uint64) -> wp.uint64:
    """Those of the edges eb (bits) of B whose closest points with A's edge are interior to both
    (edge_vs_edge), walking only the set bits (BitWalk): on the CPU, 1e4 pile, the count took
    18.6 ms against 22.0 when it stepped through every edge index up to the last candidate."""
    crossing = wp.uint64(0)
    c = bit_walk(bits)
    while c.rest != wp.uint64(0):
        if b_edge_hit(geom, it, c.index).valid != 0:
            crossing = crossing | c.mask
        c = bit_walk_next(c)
    return crossing


@wp.func
def far_crossing(geom: ShapeGeometry, it: EdgeItem, eb: int) -> bool:
    """Edge eb >= EDGE_BITS of B: within A's bounding reach and crossing A's edge."""
    return far_in_reach(geom, it, eb, F0) and b_edge_hit(geom, it, eb).valid != 0


@wp.kernel(cuda_max_registers=64)
def list_may_cross(geom: ShapeGeometry, bodies: Bodies, pairs: PairList, work: EdgeWork, listing: EdgeListing,
                   motion: Motion, workers: int):
    """As the sub-contact list is made, after list_sub_contacts: per item of the edge-pair work
    list, the candidate edges of B that may cross A's edge while the list is kept (may_cross_bits,
    widened by a_edge_motion) into work.may_cross, the items with any (or with edges past
    EDGE_BITS that may) into work.live (n zeroed before), and listing.tally (zeroed before) from
    which keep_pairs chooses how each step tests them."""
    i = wp.tid()
    while i < wp.min(work.n[0], work.slot.shape[0]):
        it = edge_item(geom, bodies, pairs, work, i)
        m = a_edge_motion(geom, motion, it)
        bits = may_cross_bits(geom, it, listing.near_b[it.slot], m)
        work.may_cross[i] = bits
        far = int(0)
        for eb in range(EDGE_BITS, geom.edge_count[it.p.sb]):
            if far_may_cross(geom, it, eb, m):
                far += 1
        n = set_bits(bits) + far
        add_count(listing.tally, 0, n)  # every thread: the warp adds once
        add_count(listing.tally, 1, set_bits(crossing_bits(geom, it, bits)))
        add_count(listing.tally, 2, far)
        k = add_count(work.live.n, 0, wp.where(n > 0, 1, 0))
        if n > 0:
            work.live.slot[k] = i
        i += workers


@wp.struct
class QueuePlace:
    """Where an item's crossing pairs go on in the queue: the next place and the queue's end."""

    next: int
    end: int


@wp.func
def queue_crossings(work: EdgeWork, errors: wp.array(dtype=wp.int32), counter: wp.array(dtype=wp.int32), i: int,
                    bits: wp.uint64, n: int) -> QueuePlace:
    """n crossing pairs of item i into work.crossing, their places taken from counter[0] (one
    add_count per warp: every thread calls it): first those of `bits` (B's edges); the rest (the
    count's edges past EDGE_BITS) from the place returned. Places past the capacity are flagged."""
    out = QueuePlace()
    q = add_count(counter, 0, n)
    out.end = wp.min(q + n, work.cross_edge.shape[0])
    if q + n > out.end:
        wp.atomic_or(errors, ERR_POOL_OVERFLOW, ERR_EDGE_WORK_BIT)
    w = bit_walk(bits)
    while w.rest != wp.uint64(0):
        if q < out.end:
            work.crossing.slot[q] = i
            work.cross_edge[q] = w.index
        q += 1
        w = bit_walk_next(w)
    out.next = q
    return out


@wp.func
def keep_pairs(work: EdgeWork, listing: EdgeListing) -> bool:
    """Keep the pairs that may cross as crossing pairs (each step's planes pass tests them, a thread
    each: no count) when there are no more of them than the count's threads and its crossings
    would be (a thread each, a pose each), none is past EDGE_BITS and they fit the crossing
    queue; else each step's count tests the live items. H100, same call: the 1e4 pile (9.15
    pairs per body may cross, 6.55 live items, 7.12 crossing) ran 10,202 steps/s with the pairs
    kept against 9,429 with the count; the 1e6-cell hex sheet (at 1e4 cells 36,728 pairs, 12,234
    live items, 3,099 crossing: side-by-side cells' parallel edges and edges meeting at corners)
    1.68 ms per step kept against 1.50."""
    n = listing.tally[0]
    return listing.tally[2] == 0 and n <= work.live.n[0] + listing.tally[1] and n <= work.cross_edge.shape[0]


@wp.kernel
def emit_edge_work(work: EdgeWork, listing: EdgeListing, errors: wp.array(dtype=wp.int32), workers: int):
    """After list_may_cross, if keep_pairs: each item's pairs that may cross into the crossing queue
    (work.kept, zeroed before, counts them); else nothing (kept stays 0). finish_edge_listing
    follows."""
    if not keep_pairs(work, listing):
        return
    i = wp.tid()
    while i < wp.min(work.n[0], work.slot.shape[0]):
        bits = work.may_cross[i]
        queue_crossings(work, errors, work.kept, i, bits, set_bits(bits))
        i += workers


@wp.kernel
def finish_edge_listing(work: EdgeWork):
    """Single thread, last in the listing: the crossing queue starts as the kept pairs (this step's
    too: begin_step ran before the listing), and the count gets no live item when they
    are kept (emit_edge_work)."""
    work.crossing.n[0] = work.kept[0]
    if work.kept[0] > 0:
        work.live.n[0] = 0


@wp.kernel(cuda_max_registers=64)
def count_edge_pairs(geom: ShapeGeometry, bodies: Bodies, pairs: PairList, work: EdgeWork,
                     errors: wp.array(dtype=wp.int32), halt: wp.array(dtype=wp.int32), workers: int):
    """Every step, the live items of the edge-pair work list (those that may cross, list_may_cross;
    none when emit_edge_work kept the pairs): edge_vs_edge of A's edge against those edges of B;
    the crossing pairs go to work.crossing after the kept ones, an item's together (the queue
    set back to the kept ones by begin_step), for planes_edge_pairs. Run over
    every item and all of its candidate edges of B (8 times the tests that cross), this pass was
    the longest of the 1e4 pile's steps on the H100 (26 of 115 µs, 0aba2a2). Nothing while
    halt[0] != 0 (begin_step).
    The planes test runs in its own pass, a thread per crossing pair: here, a GPU warp ran its
    face loops as long as its lane with the most crossings (the 1e4 pile's items have 0 to 5, 0.4
    on average: 18 % lane use), and the two passes together took 2.75 ms at 1e6 on the H100
    against 3.45 for this kernel with the planes loop (benchmarks/results/h100_planes_pass_vs_1b9031f.json).
    The kept list of crossing pairs that may cross, a thread each in the planes pass (d277ff2),
    was 12 times the crossings of a hex sheet at rest (side-by-side cells: parallel edges, edges
    meeting at corners), and the 1e6-cell sheet's step took 1.68 ms against 1.50.
    An item's crossings are counted first, then queued with one add_count per item: edges past
    EDGE_BITS (shapes of more than 64 edges) are tested twice. Queueing them as found, with the
    add_count right after the bit loop, gave the same lists but on the H100 (1e6 pour) the count
    took 2.19 ms against 1.55, the planes pass 1.61 against 1.19 and the write pass 0.91 against
    0.57 (benchmarks/results/h100_session12.json). Not profiled; the likely cause is that the
    warp's lanes reached that add_count apart, so it added per lane (more atomics on one counter)
    and queued the warp's crossings among other warps' (scattered reads in the later passes).
    Capped at 64 registers (ptxas sm_90: 68/92 B of spills): with the planes loop, on the H100,
    1e5-body settled pile (e49af4e), 0.345 ms against 0.393 uncapped and 0.364 at 80
    (benchmarks/results/h100_e49af4e_vs_e59bde5.json)."""
    if halt[0] != 0:
        return
    k = wp.tid()
    while k < wp.min(work.live.n[0], work.live.slot.shape[0]):
        i = work.live.slot[k]
        it = edge_item(geom, bodies, pairs, work, i)
        neb = geom.edge_count[it.p.sb]
        bits = crossing_bits(geom, it, work.may_cross[i])
        n = set_bits(bits)
        for eb in range(EDGE_BITS, neb):
            if far_crossing(geom, it, eb):
                n += 1
        place = queue_crossings(work, errors, work.crossing.n, i, bits, n)
        q = place.next
        for eb in range(EDGE_BITS, neb):
            if far_crossing(geom, it, eb):
                if q < place.end:
                    work.crossing.slot[q] = i
                    work.cross_edge[q] = eb
                q += 1
        k += workers


@wp.func
def previous_edge_entry_at(hist_in: History, guess: int, slot: int, feature: int) -> int:
    """previous_edge_entry, looked up first at `guess` (the entry this crossing pair took last
    step): taken if it is one of last step's entries with this slot and feature (each is listed
    once per step), so any guess gives the walk's answer."""
    q = guess - hist_in.v_cap
    if q >= 0 and q < wp.min(hist_in.used[1], hist_in.slot.shape[0] - hist_in.v_cap):
        if hist_in.slot[guess] == slot and hist_in.feature[guess] == feature:
            return guess
    return previous_edge_entry(hist_in, slot, feature)


def planes_pass_kernel(in_float32: bool):
    """The planes pass, its tests in float32 (planes_float32.edge_pair_may_pass: it lets through
    every pair float64 does, and a few more within float32's rounding) or in float64."""

    @wp.kernel(cuda_max_registers=80, name="planes_edge_pairs32" if in_float32 else "planes_edge_pairs")
    def planes_pass(geom: ShapeGeometry, bodies: Bodies, pairs: PairList, work: EdgeWork, hist_in: History,
                    hist_out: History, errors: wp.array(dtype=wp.int32), halt: wp.array(dtype=wp.int32),
                    workers: int):
        """Crossing pairs (the kept pairs that may cross, then the count's): edge_vs_edge and
        planes_allow at this step's poses; a pair that passes takes the next entry of this
        step's edge family (hist_out.used[1], zeroed by begin_step), is pushed on its pair's
        list there (atomic exchange of e_head; every head of hist_out is empty at the step's start,
        see contact.edge_contact_forces) and finds last step's entry of its feature
        (previous_edge_entry_at: where the crossing pair's entry of last step was, else along the
        pair's list; for the force kernel's spring and hint). Entries past the family's
        capacity are flagged (ERR_POOL_OVERFLOW). On the CPU a step's entries come in crossing order
        (items, then B's edge). Nothing while halt[0] != 0 (begin_step)."""
        if halt[0] != 0:
            return
        j = wp.tid()
        cap = hist_out.slot.shape[0] - hist_out.v_cap
        while j < wp.min(work.crossing.n[0], work.cross_edge.shape[0]):
            i = work.crossing.slot[j]
            eb = work.cross_edge[j]
            slot = work.slot[i]
            ea = work.edge[i]
            p = pair_pose(bodies, pairs, slot)
            allowed = bool(False)
            if wp.static(in_float32):
                allowed = edge_pair_may_pass(geom, p.sa, p.sb, pair_frame32(geom, p), ea, eb)
            else:
                it = posed_edge_item(geom, p, slot, ea)
                eh = b_edge_hit(geom, it, eb)  # the kept pairs may not cross now (the count's all do)
                allowed = eh.valid != 0 and planes_allow(geom, it, eh)
            q = add_count(hist_out.used, 1, wp.where(allowed, 1, 0))  # every thread: the warp adds once
            taken = int(-1)
            if allowed:
                if q < cap:
                    k = geom.vert_count[p.sa] + geom.vert_count[p.sb] + ea * geom.edge_count[p.sb] + eb
                    taken = hist_out.v_cap + q
                    hist_out.slot[taken] = slot
                    hist_out.feature[taken] = k
                    hist_out.e_next[q] = wp.atomic_exch(hist_out.e_head, slot, taken)
                    hist_out.e_prev[q] = previous_edge_entry_at(hist_in, work.cross_entry[j], slot, k)
                else:
                    wp.atomic_or(errors, ERR_POOL_OVERFLOW, ERR_EDGE_FAMILY_BIT)
            work.cross_entry[j] = taken
            j += workers

    return planes_pass


planes_edge_pairs = planes_pass_kernel(False)
planes_edge_pairs32 = planes_pass_kernel(True)  # CollisionPipeline(filter_precision="float32")


@wp.kernel
def list_sub_contacts(geom: ShapeGeometry, bodies: Bodies, pairs: PairList, touching: SlotList,
                      margins: wp.array(dtype=wp.float64), hist: History, work: EdgeWork, listing: EdgeListing,
                      errors: wp.array(dtype=wp.int32), flags: ListFlags, workers: int):
    """Pairs kept by the cull (workers: as contact.vertex_contact_forces): vertex candidates into
    this step's list (hist.used zeroed before), candidate edges into the edge-pair work list
    (work.n zeroed before); entries or items that do not fit are dropped and flagged
    (ERR_POOL_OVERFLOW). Thread 0 lowers the listing's flag, raises the keep's and counts it."""
    i = wp.tid()
    if i == 0:
        flags.list_due[0] = 0
        flags.keep_due[0] = 1
        flags.lists_made[0] = flags.lists_made[0] + 1
    while i < touching.n[0]:
        list_pair(geom, bodies, pairs, touching.slot[i], margins, hist, work, listing, errors)
        i += workers


@wp.struct
class StepStart:
    """What a step sets back besides the contact pass's queues: the forces (zeroed by
    screen_vertex_entries, before every kernel that adds to them) and the step counter
    (begin_step)."""

    f: wp.array(dtype=wp.vec3d)  # per body: force [N] (world), which the step's force phases add to
    t: wp.array(dtype=wp.vec3d)  # per body: torque about the COM [N m] (world)
    step: wp.array(dtype=wp.int32)  # [2]: [0] the index of the step in progress, [1] the steps done


def screen_kernel(in_float32: bool):
    """The per-step screen of the vertex family, its plane tests in float32 or in float64."""

    @wp.kernel(name="screen_vertex_entries32" if in_float32 else "screen_vertex_entries")
    def screen(geom: ShapeGeometry, bodies: Bodies, pairs: PairList, touching: SlotList, hist_in: History,
               hist: History, start: StepStart, halt: wp.array(dtype=wp.int32), workers: int):
        """Every step: the listed vertex-family entries (in `hist`, the side this step writes) that may
        touch go to hist.screened, each with its entry of last step's list (hist_in; previous_entry)
        and the feature hint it left there; the rest get a zero spring. An entry is dropped when its
        vertex lies farther than the gap beyond the other body's bounding reach or one of its face
        planes (the first exits of contact.vertex_sub_contact; in float32 if so chosen, dropped only where
        float64 surely drops it: planes_float32.vertex_may_touch32), or when its hinted feature is its
        closest one (narrow_phase.hinted_hit) at the gap or farther: then the hint it stores is the one
        the force kernel would have (the full evaluation's answer, exactly). So the force kernel runs
        on the entries that touch and the few whose hint failed: in a settled 1e4 pile the plane
        tests drop 23 % of the list and the hint 36 % of the rest, the hint failing for 0.04 % (CPU,
        2026-12-14); a warp of it ran with 16 of 32 lanes active when the not-touching entries went
        with it (ncu, H100). The queue places come from add_count: one atomic per warp, not per kept
        entry, and the queue keeps each warp's entries in list order, which the force kernel then
        reads (H100, 1e6 pour: screen 0.86 -> 0.52 ms, vertex forces 3.20 -> 2.96 ms). hist.used[2]
        is zeroed before. Also zeroes what both force kernels add to, so that they wait for this
        launch alone (CollisionPipeline.contact): the stiffness sums of the pairs kept by the cull, and
        the bodies' forces and torques (start), which the force phases after the pass add to too.
        Nothing while halt[0] != 0 (begin_step): the forces stay those of the last step that ran."""
        if halt[0] != 0:
            return
        i = wp.tid()
        while i < touching.n[0]:
            hist.stiff[touching.slot[i]] = F0
            i += workers
        b = wp.tid()
        while b < start.f.shape[0]:
            start.f[b] = wp.vec3d(F0, F0, F0)
            start.t[b] = wp.vec3d(F0, F0, F0)
            b += workers
        j = wp.tid()
        while j < wp.min(hist.used[0], hist.v_cap):
            v = vertex_side(geom, entry_pose(bodies, pairs, hist, j), hist.feature[j])
            gap = geom.radius[v.sv] + geom.radius[v.sp]
            q = wp.vec3d()
            keep = bool(False)
            if wp.static(in_float32):
                keep = vertex_may_touch32(geom, v, gap)
                if keep:
                    q = vertex_point(geom, v)
            else:
                q = vertex_point(geom, v)
                keep = not (wp.length(q) > bounding_reach(geom, v.sp, gap) or beyond_a_plane(geom, v.sp, q, gap))
            prev = int(-1)
            hint = NO_HINT
            if keep:
                prev = previous_entry(hist_in, hist, j)
                if prev >= 0:
                    hint = hist_in.hint[prev]
                h = hinted_hit(geom, v.sp, q, feature_tolerance(geom, v.sp), hint)
                if h.kind >= 0 and gap - h.sep <= F0:  # the force kernel's no-overlap exit, by the same hit
                    keep = False
                    hist.hint[j] = hint_of(h)
                # for the force kernel, which evaluates the same point: a hint found right skips its
                # region tests, one found wrong is not tried again (the full search follows either way)
                hint = wp.where(h.kind >= 0, hint + HINT_CHECKED, NO_HINT)
            if not keep:
                hist.slip[j] = wp.vec3d(F0, F0, F0)
            k = add_count(hist.used, 2, wp.where(keep, 1, 0))  # every thread: the warp adds once
            if keep:
                hist.screened[k] = j
                hist.screened_prev[k] = prev
                hist.screened_hint[k] = hint
            j += workers

    return screen


screen_vertex_entries = screen_kernel(False)
screen_vertex_entries32 = screen_kernel(True)  # CollisionPipeline(filter_precision="float32")


@wp.struct
class StepGate:
    """Whether a step runs (begin_step decides for a step of a captured block; its later kernels
    read `halt`). A gated step stops while a body is past the pair list's skin trigger (the
    rebuild runs between launches), while it lies before `skip` (a block launched again past the
    steps done), and, without the listing's conditional node and the count (lists = 0: a lean
    block's later steps), while a list or a keep is due or the count has live items, where the
    host goes on with the full graph (dpdem_warp.simulator)."""

    halt: wp.array(dtype=wp.int32)  # [1] 1: the step does nothing; set by a gated step's begin_step, else given
    skin_used: wp.array(dtype=wp.int32)  # [1] broad_phase.Motion.skin_used
    skip: wp.array(dtype=wp.int32)  # [1] the block's steps a launch passes over
    step: int  # the step's place in its captured block; -1: not gated (halt given: direct steps)
    lists: int  # 1: the step holds the listing's node and the count; 0: it stops where it needs either


@wp.func
def step_stops(gate: StepGate, flags: ListFlags, work: EdgeWork) -> bool:
    """A gated step's decision (StepGate); a step not gated reads its given flag. A step without
    the listing's node and the count (gate.lists = 0) stops while a list or keep is due or the
    count has live items (count_edge_pairs)."""
    if gate.step < 0:
        return gate.halt[0] != 0
    return gate.skin_used[0] != 0 or gate.step < gate.skip[0] or (
        gate.lists == 0 and (flags.list_due[0] != 0 or flags.keep_due[0] != 0 or work.live.n[0] != 0))


@wp.kernel
def begin_step(start: StepStart, flags: ListFlags, used: wp.array(dtype=wp.int32), work: EdgeWork, gate: StepGate):
    """First in a step, one thread: whether the step runs (step_stops; a gated step's halt flag
    is set here and read by the step's later kernels: a flag no kernel of the step raises, where
    the skin flag itself, which the integration raises, let a GPU's later blocks of that
    integration see it raised and skip their bodies); advances the step counter (start.step:
    [0] = this step's index, the steps done before it; [1] = the steps done with it), sets
    either = list_due or keep_due (the motion check raised list_due as the last step's bodies
    were integrated, or a direct step's check did, before this launch), empties this step's edge
    family and vertex screen queue (`used` of the side it writes, [1] and [2]) and sets the queue
    of crossing pairs back to the kept ones (EdgeWork.kept), for the planes pass, the screen and
    the count, which fill them with atomics. The forces are zeroed by the screen
    (screen_vertex_entries), so this launch is one thread, not one per body.
    A step that stops does nothing: either = 0, the forces stay those of the last step that ran
    (the loads a user reads), and every later kernel of the step returns at once."""
    stop = step_stops(gate, flags, work)
    if gate.step >= 0:
        gate.halt[0] = wp.where(stop, 1, 0)
    if stop:
        flags.either[0] = 0
        return
    start.step[0] = start.step[1]
    start.step[1] = start.step[1] + 1
    flags.either[0] = wp.where(flags.list_due[0] != 0 or flags.keep_due[0] != 0, 1, 0)
    used[1] = 0
    used[2] = 0
    work.crossing.n[0] = work.kept[0]


@wp.kernel
def keep_vertex_list(listed: SlotList, src: History, dst: History, flags: ListFlags, workers: int):
    """At the start of the step after the one that made the sub-contact list (into src, this
    step's hist_in): its vertex family and the per-slot ranges of every listed slot copied into
    this step's side (dst), so that both sides hold the same vertex list until the next listing;
    lowers the keep's flag."""
    i = wp.tid()
    if i == 0:
        dst.used[0] = src.used[0]
        flags.keep_due[0] = 0
    j = i
    while j < wp.min(src.used[0], src.v_cap):
        dst.slot[j] = src.slot[j]
        dst.feature[j] = src.feature[j]
        j += workers
    k = i
    while k < listed.n[0]:
        s = listed.slot[k]
        dst.v_start[s] = src.v_start[s]
        dst.v_count[s] = src.v_count[s]
        k += workers
