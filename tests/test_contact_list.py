"""The sub-contact list kept over steps (collision.CollisionPipeline, list_margin): a kept list
gives the forces of a list made afresh with no margin, and the motion check asks for a new list
when a body's translation or rotation may have used up half the margin."""
import os
import sys

import numpy as np
import pytest
import warp as wp
from scipy.spatial.transform import Rotation

from dpdem_warp.kernels import contact as ck
from dpdem_warp.kernels.geometry import ShapeGeometry
from dpdem_warp.kernels.narrow_phase import HINT_CHECKED
from dpdem_warp.simulator import Simulator

sys.path.insert(0, os.path.dirname(__file__))
from dem_scenes import assert_same_motion, falling_pour  # noqa: E402


def after_contact_pass(sim, read, margin=None):
    """read(), after one contact pass from the current state and history, with the list the
    pipeline holds (margin None) or made afresh with that margin for every body; every array is
    put back after."""
    c = sim.collision
    saved = {k: a.numpy().copy() for k, a in sim.checkpoint_arrays().items()}
    kept = c.parity, c.list_margin, c.list_margin_max, c.list_horizon
    sim.state.f.zero_()
    sim.state.t.zero_()
    if margin is not None:
        c.list_margin = c.list_margin_max = margin
        c.list_horizon = 0.0
        c.list_due.fill_(1)
    c.contact(sim.bodies, sim.law)
    out = read()
    for k, a in sim.checkpoint_arrays().items():
        a.assign(saved[k])
    c.parity, c.list_margin, c.list_margin_max, c.list_horizon = kept
    return out


def contact_forces(sim, margin=None):
    """Force and torque of one contact pass (after_contact_pass)."""
    return after_contact_pass(sim, lambda: (sim.state.f.numpy().copy(), sim.state.t.numpy().copy()), margin)


@wp.kernel
def vertex_entry_touches(geom: ShapeGeometry, bodies: ck.Bodies, law: ck.ContactLaw, pairs: ck.PairList,
                         hist: ck.History, out: wp.array(dtype=wp.int32)):
    """Listed vertex-family entry j by its full sub-contact evaluation now: bit 0 it touches (a
    force), bit 1 its overlap is positive."""
    j = wp.tid()
    if j < hist.used[0]:
        g = ck.vertex_feature(geom, ck.entry_pose(bodies, pairs, hist, j), hist.feature[j], law.blend, ck.NO_HINT)
        out[j] = g.valid + 2 * int(g.delta > wp.float64(0.0))


def test_vertex_screen_drops_only_entries_that_cannot_touch(device):
    """The per-step screen (contact_candidates.screen_vertex_entries) passes every listed vertex
    sub-contact with a positive overlap, so every one that touches, by the full evaluation of
    every entry at the pose the pass saw, at steps along the pour; and it does drop entries (a
    quarter of a pile's list), so the check is not vacuous."""
    sim = falling_pour(device, list_margin=3e-3, rebuild_interval=200)
    c = sim.collision
    dropped = touching = 0

    def screen_and_evaluation():
        h = c.hist[c.parity]  # the side the pass wrote, at the pose it saw
        listed, screened = (int(u) for u in h.used.numpy()[[0, 2]])
        code = wp.zeros(h.v_cap, dtype=wp.int32, device=device)
        wp.launch(vertex_entry_touches, listed, [sim.model.geometry, sim.bodies, sim.law, c.pairs, h, code],
                  device=device)
        passed = np.zeros(listed, dtype=bool)
        passed[h.screened.numpy()[:screened]] = True
        return passed, code.numpy()[:listed]

    for _ in range(4):
        sim.run(int(0.08 / sim.dt))
        passed, code = after_contact_pass(sim, screen_and_evaluation)
        touches, overlaps = (code & 1).astype(bool), (code & 2).astype(bool)
        assert np.all(passed[overlaps]), f"{int((overlaps & ~passed).sum())} overlapping entries screened out"
        dropped += int((~passed).sum())
        touching += int(touches.sum())
    assert touching > 100 and dropped > 100


def broken_hex_sheet(device, use_graph: bool):
    """400 hex cells (r = 2 cm), 30 % of their bonds broken, small random velocities: the broken
    seams' side-by-side edges may cross, more pairs than the live items and the crossings, so
    they are not kept (contact_candidates.keep_pairs) and each step's count tests live items."""
    from bond_scenes import bond_material, build
    from dpdem_warp.sheet import hex_sheet
    s = build(hex_sheet(20.0, 20.0 * np.sqrt(3.0) / 2.0, 0.5, 1.0, z_bottom=-0.25), bond_material(), device=device,
              radius=0.02)
    rng = np.random.default_rng(1)
    n = s.bonds.n_bonds
    gone = rng.random(n) < 0.3
    for name in ("mask", "intact"):
        a = getattr(s.phase.arrays, name)
        v = a.numpy()
        v[:n][gone] = 0
        a.assign(v)
    s.state.v.assign(rng.normal(0.0, 1e-3, (s.model.n_bodies, 3)))
    return Simulator(s.model, s.state, dt_factor=0.5, phases=[s.phase], use_graph=use_graph, block_steps=10,
                     reference_speed=1.0)


def test_lean_blocks_stop_where_the_count_has_items(device):
    """A lean block's later steps hold no edge-pair count (simulator.LISTING_STEPS): where the
    pairs that may cross are not kept, the count has live items, and such a step stops; the block
    goes on in the full graph, and the blocks after it start there. Four captured blocks of 10
    steps end where 40 direct steps end: on the CPU bit for bit, on CUDA to 1e-12 m. Without the
    stop, the lean steps would have no edge entries from the count: the forces differ."""
    graph, direct = broken_hex_sheet(device, True), broken_hex_sheet(device, False)
    for sim in (graph, direct):
        sim.run(40)
    c = graph.collision
    assert int(c.edge_work.kept.numpy()[0]) == 0 and int(c.edge_work.live.n.numpy()[0]) > 0
    assert int(c.hist[c.parity].used.numpy()[1]) > 0  # edge entries from the count
    assert graph.graph_launches == {"lean": 1, "full": 4}  # the first block stopped at its step 2
    assert_same_motion(graph, direct, device)


def test_checked_hints_stay_in_their_step(device):
    """The screen hands the force kernel the hints it found right for this step's points, marked
    HINT_CHECKED (the force kernel then skips their region tests); the hints stored for the next
    step, whose points differ, are plain on both sides of the history, along the pour."""
    sim = falling_pour(device)
    c = sim.collision
    marked = 0
    for _ in range(3):
        sim.run(int(0.08 / sim.dt))
        h = c.hist[c.parity]  # the side the last step wrote
        marked += int((h.screened_hint.numpy()[: int(h.used.numpy()[2])] >= HINT_CHECKED).sum())
        for side in c.hist:
            assert (side.hint.numpy() < HINT_CHECKED).all()
    assert marked > 100  # the screen did mark hints: the check above is not vacuous


@pytest.mark.parametrize("margins", ["one", "per_body"])
def test_kept_list_gives_the_forces_of_a_fresh_one(device, margins):
    """Along a pour (grains falling at up to 2.5 m/s into a pile), at steps that keep a list made
    steps before: forces and torques equal those of a list made at that step with no margin, to
    summation order (the kept list holds every sub-contact that touches, plus some that do not).
    Margins: one of 3 mm for all (half a grain's dilation radius; it lasts ~20 steps here), or
    per body, sized to last 100 steps at the body's speed, within [0.6 mm, skin/4] (the pair's
    tests then use the mean of its two bodies' margins). The two take the two ways of testing the
    edge pairs that may cross each step (contact_candidates.keep_pairs): kept as crossing pairs
    ("one"), and left to the count ("per_body")."""
    options = dict(list_margin=3e-3, list_steps=0) if margins == "one" else dict(list_steps=100)
    sim = falling_pour(device, rebuild_interval=200, **options)
    c = sim.collision
    sim.run(int(0.25 / sim.dt))  # the lower layers have landed, the upper ones are falling onto them
    lists0, steps0 = int(c.lists_made.numpy()[0]), sim.steps_done
    checked, modes = 0, []
    for _ in range(12):
        sim.run(23)
        c.update_pairs(sim.state, sim.bodies, conditional_rebuild=False)  # the next step's checks
        if c.list_due.numpy()[0] or c.cond.numpy()[0]:
            continue
        modes.append("kept" if int(c.edge_work.kept.numpy()[0]) > 0 else "count")
        f_kept, t_kept = contact_forces(sim)
        f_new, t_new = contact_forces(sim, margin=0.0)
        scale_f, scale_t = np.abs(f_new).max(), np.abs(t_new).max()
        assert scale_f > 1.0  # contacts are loaded (not a vacuous comparison)
        # round-off: the same sub-contact forces summed in another order (~1e-16 relative each;
        # a missed sub-contact changes a body's force by a whole contact force, > 1e-3 of the largest)
        np.testing.assert_allclose(f_kept, f_new, rtol=0, atol=1e-9 * scale_f)
        np.testing.assert_allclose(t_kept, t_new, rtol=0, atol=1e-9 * scale_t)
        checked += 1
    steps = sim.steps_done - steps0
    lists = int(c.lists_made.numpy()[0]) - lists0
    m = c.motion.margin.numpy()
    print(f"{checked} checks; {lists} lists in {steps} steps (margins {m.min():.1e} to {m.max():.1e} m)")
    print("ways of testing the edge pairs at the checks:", modes)
    assert checked >= 6
    assert lists < steps / 3  # the lists are kept (else the comparison tests nothing)
    assert ("kept" if margins == "one" else "count") in modes
    if margins == "per_body":  # the grains' margins differ (else it is the other case again)
        g = m[sim.model.body_kind == 0]
        print(f"grains at the least margin {(g == c.list_margin).sum()}, at the most {(g == c.list_margin_max).sum()}, of {g.size}")
        assert (g < 0.5 * c.list_margin_max).sum() > 10 and (g == c.list_margin_max).sum() > 10


def test_list_margins_follow_the_speeds_at_the_listing(device):
    """Each body's list margin, as the list is made: 2 × (|v| + bound × |ω|) × list_steps × dt,
    within [list_margin, list_margin_max], from the velocities of that step (falling grains span
    the range from the least margin to the most)."""
    sim = falling_pour(device, list_steps=100)
    c = sim.collision
    sim.run(int(0.15 / sim.dt))
    v, w = sim.state.v.numpy(), sim.state.w.numpy()
    c.list_due.fill_(1)
    got = after_contact_pass(sim, lambda: c.motion.margin.numpy().copy())
    reach = 2.0 * (np.linalg.norm(v, axis=1) + sim.model.bounds * np.linalg.norm(w, axis=1)) * 100 * sim.dt
    expected = np.clip(reach, c.list_margin, c.list_margin_max)
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=0)
    assert (got == c.list_margin).any() and (got == c.list_margin_max).any() and \
        ((got > c.list_margin) & (got < c.list_margin_max)).any()


@pytest.mark.parametrize("motion", ["translation", "rotation"])
def test_motion_past_half_the_margin_asks_for_a_list(device, motion):
    """A body moved just under half its list margin keeps the list; just over asks for a new one,
    by translating its COM or by turning it about its COM (a point at the bounding radius moves
    bound × angle at most; the check's angle, 2 tan(angle/2), is within 3e-5 of it here). The
    body falls, so its margin is above the least one (per-body margins)."""
    sim = falling_pour(device)
    c = sim.collision
    sim.step()  # the first step makes the list
    c.list_due.zero_()
    body = int(np.flatnonzero(sim.model.body_kind == 0)[0])
    half = 0.5 * c.motion.margin.numpy()[body]
    assert half > 0.5 * c.list_margin * 1.5
    x0, q0 = sim.state.x.numpy().copy(), sim.state.q.numpy().copy()
    for factor, expected in ((0.99, 0), (1.01, 1)):
        x, q = x0.copy(), q0.copy()
        if motion == "translation":
            x[body] = c.motion.x_list.numpy()[body] + factor * half * np.array([0.6, 0.0, 0.8])
            q[body] = c.motion.q_list.numpy()[body]
        else:
            angle = factor * half / sim.model.bounds[body]
            turn = Rotation.from_rotvec([0.0, angle, 0.0])
            q[body] = (turn * Rotation.from_quat(c.motion.q_list.numpy()[body])).as_quat()
            x[body] = c.motion.x_list.numpy()[body]
        sim.state.x.assign(x)
        sim.state.q.assign(q)
        c.list_due.zero_()
        c.update_pairs(sim.state, sim.bodies, conditional_rebuild=False)
        assert int(c.list_due.numpy()[0]) == expected, f"{motion} by {factor} × half the margin"


def test_list_margin_is_checked():
    with pytest.raises(ValueError, match="list_margin"):
        falling_pour("cpu", list_margin=-1e-3)
    with pytest.raises(ValueError, match=r"list_margin_max = 0.0005: must be a finite length >= list_margin \(0.001 m\)"):
        falling_pour("cpu", list_margin=1e-3, list_margin_max=5e-4)
    with pytest.raises(ValueError, match="list_steps = -1: must be an integer >= 0"):
        falling_pour("cpu", list_steps=-1)


def test_blocks_stopped_at_the_skin_trigger_rebuild_as_direct_steps(device, landed_pour):
    """With a 3 mm skin the landed pour passes the skin trigger within every captured block of 20
    steps: each such block stops there, the host rebuilds the pair list (its own captured graph)
    and launches the block's rest. The rebuild carries the history side that the last step wrote,
    so a block stopped after an odd number of steps needs the rebuild graph of the other parity;
    with one graph for both (before the sixteenth session) the pairs' springs were read from the
    wrong side at each such rebuild (this test failed then; 200 such steps ended 5.9e-5 m away from
    direct launches). Now they end where the direct steps end: on the CPU bit for bit, on CUDA to
    1e-12 m (the atomics' order differs)."""
    arrays, scalars = landed_pour(device)
    out, parities = [], []
    for use_graph in (True, False):
        sim = falling_pour(device, list_margin=3e-3, block_steps=20, skin=3e-3, rebuild_interval=1000)
        sim.use_graph = use_graph
        sim.restore(arrays, scalars)
        rebuild = sim._rebuild_now

        def recorded(sim=sim, rebuild=rebuild):
            parities.append(sim.collision.parity)
            rebuild()

        sim._rebuild_now = recorded
        sim.run(60)
        out.append(sim)
    graph, direct = out
    # the captured run rebuilt between blocks at the other parity than its first block's (an odd stop)
    assert 1 - scalars["parity"] in parities
    assert_same_motion(direct, graph, device)


def test_the_side_a_step_writes_starts_with_empty_edge_lists(device, landed_pour):
    """The planes pass pushes a step's edge entries on heads the step before emptied (the edge
    force kernel empties them by the slots their entries were pushed to). After rebuilds that move
    pairs to other slots (the carry rewrites the slots of the entries it carries), no head of the
    side the next step writes is left: checked after each of 200 direct steps of the landing pour."""
    arrays, scalars = landed_pour(device)
    sim = falling_pour(device, list_margin=3e-3)
    sim.restore(arrays, scalars)
    c = sim.collision
    moved = 0
    for _ in range(200):
        other = c.pairs.other.numpy().copy()
        sim.step()
        moved += int((c.pairs.other.numpy() != other).any())
        assert (c.hist[1 - c.parity].e_head.numpy() == -1).all(), f"a head left at step {sim.steps_done}"
    assert moved >= 2 and int(c.hist[c.parity].used.numpy()[1]) > 0  # slots moved; edge entries listed


def test_captured_blocks_list_as_direct_steps(device, landed_pour):
    """The listing sits in a conditional node of a captured block's first steps (CPU graphs here,
    CUDA graphs on a GPU); a later step of the lean graph stops where a list is due, and the
    block goes on in the full graph, whose every step holds the node (simulator.LISTING_STEPS).
    From one landed state, three captured blocks of 20 steps end where 60 directly launched steps
    end, with the same lists: on the CPU bit for bit (before the gate the two could list a step
    apart, and agreed to 1e-12 m), on CUDA to 1e-12 m (the atomics' order)."""
    arrays, scalars = landed_pour(device)
    out = []
    for use_graph in (True, False):
        sim = falling_pour(device, list_margin=3e-3, block_steps=20)
        sim.use_graph = use_graph
        sim.restore(arrays, scalars)
        lists0 = int(sim.collision.lists_made.numpy()[0])
        sim.run(60)
        out.append((sim, int(sim.collision.lists_made.numpy()[0]) - lists0))
    (graph, lists_graph), (direct, lists_direct) = out
    assert graph.steps_done == direct.steps_done
    assert 0 < lists_graph == lists_direct < 30  # lists are made, and kept
    assert np.abs(direct.state.f.numpy()).max() > 1.0  # in contact
    launches = graph.graph_launches
    assert launches["lean"] >= 1 and launches["lean"] + launches["full"] > 3  # a lean block stopped for a list
    assert_same_motion(graph, direct, device)
    for sim, _ in out:  # in both schedules the last pass's edge entries are each on their pair's
        c = sim.collision  # list exactly once, and the lists hold nothing else
        h = c.hist[c.parity]
        n_edge = int(h.used.numpy()[1])
        head, nxt, owner = h.e_head.numpy(), h.e_next.numpy(), h.slot.numpy()
        walked = []
        for slot in np.flatnonzero(head >= 0):
            e = int(head[slot])
            while e >= 0:
                assert owner[e] == slot
                walked.append(e)
                e = int(nxt[e - h.v_cap])
        assert n_edge > 0 and sorted(walked) == list(range(h.v_cap, h.v_cap + n_edge))
        # the side the next step writes has no list left (its planes pass pushes on empty heads;
        # the rebuilds of these runs carried lists to new slots, which must be emptied too)
        assert (c.hist[1 - c.parity].e_head.numpy() == -1).all()
