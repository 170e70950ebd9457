"""Broad phase (SPEC §3): potential-pair list from Warp's HashGrid with a skin, rebuilt at an
interval or sooner when any body has moved more than half the skin.

Small bodies are hashed; the few bodies much larger than the typical element (structures, ships)
are kept out of the grid (they would blow up the cell size) and tested against every small body
with an oriented box in their own frame. Body i's pairs sit in slots i*M .. i*M+count[i]-1.
"""
import warp as wp

from .contact import ERR_PAIR_OVERFLOW, FLAG_DYNAMIC, Bodies, History, PairList, SlotList
from .geometry import F0, F1, HALF, ShapeGeometry

wp.set_module_options({"enable_backward": False})


@wp.struct
class BondAdjacency:
    """Bonds touching each body, CSR: entries start[i] .. start[i]+count[i]-1."""

    start: wp.array(dtype=wp.int32)
    count: wp.array(dtype=wp.int32)
    other: wp.array(dtype=wp.int32)  # the bonded partner
    bond: wp.array(dtype=wp.int32)  # the bond's index


@wp.struct
class ContactHandover:
    """How a fully failed bond hands its pair to contact: per bond its slot in the pair list (-1:
    none), and the slots the cull visits, to which the bond kernel appends that slot (pairs held
    by an intact bond are left out of them at the rebuild), raising `list_due` so that the next
    step makes the sub-contact list again."""

    bond_slot: wp.array(dtype=wp.int32)
    listed: SlotList
    list_due: wp.array(dtype=wp.int32)  # [1]


@wp.struct
class Motion:
    """Reference poses of the two lists, what each may absorb, and the flags that ask for them
    again: the pair list (rebuilt when a body's COM moved half the skin, large bodies adding
    bound × rotation angle, or after `interval` steps) and the sub-contact list (made again when
    any point of a body may have moved half its list margin). The flags are only raised by the
    motion check (check_motion): the rebuild lowers `rebuild` and `skin_used`
    (collision.CollisionPipeline.rebuild), the step after the listing lowers list_due."""

    x_pairs: wp.array(dtype=wp.vec3d)  # COM at the pair-list rebuild [m]
    q_pairs: wp.array(dtype=wp.quatd)
    large_bound: wp.array(dtype=wp.float64)  # bounding radius of large bodies, 0 for the others [m]
    half_skin: wp.float64  # [m]
    skin_used: wp.array(dtype=wp.int32)  # [1] 1 once a body moved past half_skin (zeroed at the rebuild)
    rebuild: wp.array(dtype=wp.int32)  # [1] 1: rebuild the pair list (past half_skin, or the interval elapsed)
    steps_since: wp.array(dtype=wp.int32)  # [1] steps integrated since the rebuild (count_step)
    interval: int  # steps between rebuilds at most
    x_list: wp.array(dtype=wp.vec3d)  # COM when the sub-contact list was made [m]
    q_list: wp.array(dtype=wp.quatd)
    bound: wp.array(dtype=wp.float64)  # bounding radius of every body about its COM [m]
    margin: wp.array(dtype=wp.float64)  # list margin of every body, set when the list is made [m]
    list_due: wp.array(dtype=wp.int32)  # [1] 1: make the sub-contact list at the next step


@wp.func
def rotation_angle_bound(q: wp.quatd, q_ref: wp.quatd) -> wp.float64:
    """An upper bound of the angle θ of the rotation from q_ref to q [rad]: 2 tan(θ/2) =
    2 |vec(dq)| / |w(dq)| >= θ, within θ³/12 of it (a square root and a reciprocal, where θ itself
    took an arc cosine; infinite at θ = π). It bounds what the angle bounds: a point at unit
    distance from the centre moves by less, and a direction turns by less (the listing's
    contact_candidates.a_edge_motion)."""
    dq = q * wp.quat_inverse(q_ref)
    return wp.float64(2.0) * wp.length(wp.vec3d(dq[0], dq[1], dq[2])) * (F1 / wp.abs(dq[3]))


@wp.func
def check_motion(m: Motion, i: int, x: wp.vec3d, q: wp.quatd):
    """Body i at COM x, orientation q: ask for a pair-list rebuild if it moved more than half the
    skin since the last one (small bodies by bounding sphere, rotation-free; large ones add
    bound × angle), and for a new sub-contact list if a point of it may have moved more than half
    its list margin (COM displacement + bound × angle bounds every point's; the angle by
    rotation_angle_bound)."""
    d = wp.length(x - m.x_pairs[i])
    rb = m.large_bound[i]
    if rb > F0:
        d = d + rb * rotation_angle_bound(q, m.q_pairs[i])
    if d > m.half_skin:
        m.rebuild[0] = 1
        m.skin_used[0] = 1
    if wp.length(x - m.x_list[i]) + m.bound[i] * rotation_angle_bound(q, m.q_list[i]) > HALF * m.margin[i]:
        m.list_due[0] = 1


@wp.func
def count_step(m: Motion):
    """One thread, as a step's bodies are integrated: the steps since the rebuild, and a rebuild
    asked for when they reach the interval (the next step rebuilds first: a list serves
    `interval` steps, the one made at the start as well)."""
    m.steps_since[0] = m.steps_since[0] + 1
    if m.steps_since[0] >= m.interval:
        m.rebuild[0] = 1


@wp.kernel
def moved_too_far(x: wp.array(dtype=wp.vec3d), q: wp.array(dtype=wp.quatd), m: Motion):
    """Thread per body: the motion check of the poses as they are (check_motion). Each step's
    integration checks the poses it writes (integration.integrate_bodies); this launch checks
    them where the host hands the run back to the device (a block's first direct step, the start
    of a captured block), in case they were set from outside (a restart, a test, a user's
    script)."""
    i = wp.tid()
    check_motion(m, i, x[i], q[i])


@wp.kernel
def set_list_margins(v: wp.array(dtype=wp.vec3d), w: wp.array(dtype=wp.vec3d), bound: wp.array(dtype=wp.float64),
                     base: wp.float64, cap: wp.float64, horizon: wp.float64, margin: wp.array(dtype=wp.float64)):
    """Thread per body, as the sub-contact list is made: its list margin [m] (Motion.margin),
    twice the way its points go in `horizon` [s] at its speed now (|v| + bound × |ω| bounds every
    point's), within [base, cap]. It asks for a new list at half of it (moved_too_far), so at a steady speed the
    list lasts the horizon; a pair's tests are widened by the mean of its two margins (each body's
    points move less than half its own, so no distance between them shrinks by more)."""
    i = wp.tid()
    reach = wp.float64(2.0) * (wp.length(v[i]) + bound[i] * wp.length(w[i])) * horizon
    margin[i] = wp.min(wp.max(reach, base), cap)


@wp.func
def pair_margin(margin: wp.array(dtype=wp.float64), a: int, b: int) -> wp.float64:
    """Margin of the listing tests of pair (a, b) [m]: the mean of the two bodies' list margins."""
    return HALF * (margin[a] + margin[b])


@wp.func
def bond_between(adj: BondAdjacency, i: int, j: int) -> int:
    for k in range(adj.count[i]):
        if adj.other[adj.start[i] + k] == j:
            return adj.bond[adj.start[i] + k]
    return -1


@wp.func
def append_pair(pairs: PairList, adj: BondAdjacency, i: int, j: int, n: int) -> int:
    if n < pairs.max_per_body:
        s = i * pairs.max_per_body + n
        pairs.other[s] = j
        pairs.bond[s] = bond_between(adj, i, j)
    return n + 1


@wp.kernel
def build_pairs(
    grid: wp.uint64,
    geom: ShapeGeometry,
    bodies: Bodies,
    large_ids: wp.array(dtype=wp.int32),
    large_bound: wp.array(dtype=wp.float64),
    small_bound_max: wp.float64,
    skin: wp.float64,
    adj: BondAdjacency,
    pairs: PairList,
    errors: wp.array(dtype=wp.int32),
):
    """Thread per body: list its potential partners (j > i among small bodies; every large body)."""
    i = wp.tid()
    xi = bodies.x[i]
    si = bodies.shape[i]
    ri = geom.bound[si]
    dyn_i = bodies.flags[i] == FLAG_DYNAMIC
    n = int(0)
    if large_bound[i] > F0:
        for k in range(large_ids.shape[0]):
            j = large_ids[k]
            if j > i and (dyn_i or bodies.flags[j] == FLAG_DYNAMIC):
                if wp.length(bodies.x[j] - xi) < ri + geom.bound[bodies.shape[j]] + skin:
                    n = append_pair(pairs, adj, i, j, n)
    else:
        query = wp.hash_grid_query(grid, xi, ri + small_bound_max + skin)
        j = int(0)
        while wp.hash_grid_query_next(query, j):
            if j > i and large_bound[j] <= F0 and (dyn_i or bodies.flags[j] == FLAG_DYNAMIC):
                if wp.length(bodies.x[j] - xi) < ri + geom.bound[bodies.shape[j]] + skin:
                    n = append_pair(pairs, adj, i, j, n)
        for k in range(large_ids.shape[0]):
            j = large_ids[k]
            if dyn_i or bodies.flags[j] == FLAG_DYNAMIC:
                sj = bodies.shape[j]
                p = wp.quat_rotate_inv(bodies.q[j], xi - bodies.x[j]) - geom.aabb_center[sj]
                h = geom.aabb_half[sj]
                d = wp.vec3d(wp.max(wp.abs(p[0]) - h[0], F0), wp.max(wp.abs(p[1]) - h[1], F0),
                             wp.max(wp.abs(p[2]) - h[2], F0))
                if wp.length(d) < ri + geom.radius[sj] + skin:
                    n = append_pair(pairs, adj, i, j, n)
    if n > pairs.max_per_body:
        wp.atomic_max(errors, ERR_PAIR_OVERFLOW, n)
        n = pairs.max_per_body
    pairs.count[i] = n


@wp.kernel
def carry_history(old_pairs: PairList, new_pairs: PairList, old: History, carried: History):
    """Thread per new slot: point the pair at its sub-contact list under the old pair list, if any,
    so that tangential history survives rebuilds (the pool entries themselves stay where they are;
    `carried` holds only the per-slot arrays; the entries of a carried edge list get the new slot,
    by which the next step empties the list: contact.edge_contact_forces). Every field of every
    slot is written, so what a rebuild leaves is a function of the checkpointed state (a restart
    continues bit for bit)."""
    s = wp.tid()
    M = new_pairs.max_per_body
    i = s / M
    carried.v_start[s] = 0
    carried.v_count[s] = 0
    carried.e_head[s] = -1
    carried.stiff[s] = F0
    if s - i * M >= new_pairs.count[i]:
        return
    j = new_pairs.other[s]
    for k in range(old_pairs.count[i]):
        o = i * M + k
        if old_pairs.other[o] == j:
            carried.v_start[s] = old.v_start[o]
            carried.v_count[s] = old.v_count[o]
            carried.e_head[s] = old.e_head[o]
            carried.stiff[s] = old.stiff[o]
            e = old.e_head[o]
            while e >= 0:
                old.slot[e] = s
                e = old.e_next[e - old.v_cap]


@wp.func
def contact_slot(pairs: PairList, bond_intact: wp.array(dtype=wp.int32), s: int) -> bool:
    """Slot s goes to the cull: its pair is held by no intact bond."""
    bnd = pairs.bond[s]
    if bnd < 0:
        return True
    return bond_intact[bnd] == 0


@wp.kernel
def list_slots(pairs: PairList, bond_intact: wp.array(dtype=wp.int32), handover: ContactHandover):
    """Thread per body: append its occupied slots to the compact list (handover.listed, n zeroed
    before), except those of pairs held by an intact bond; note each bond's slot (bond_slot set
    to -1 before)."""
    i = wp.tid()
    n = pairs.count[i]
    s0 = i * pairs.max_per_body
    m = int(0)
    for k in range(n):
        if pairs.bond[s0 + k] >= 0:
            handover.bond_slot[pairs.bond[s0 + k]] = s0 + k
        if contact_slot(pairs, bond_intact, s0 + k):
            m += 1
    if m == 0:
        return
    base = wp.atomic_add(handover.listed.n, 0, m)
    m = int(0)
    for k in range(n):
        if contact_slot(pairs, bond_intact, s0 + k):
            handover.listed.slot[base + m] = s0 + k
            m += 1
