"""Broad phase (SPEC §3): the potential-pair list, its rebuild triggers, the tangential history
across rebuilds, and the pair-slot overflow.

The pair list is compared with an O(N²) brute force; rebuild triggers are observed through the
list itself (a pair appears when a body is moved by hand into range); the history test compares
a block held by friction on an incline across a forced rebuild that moves its pair to another
slot against an identical run without the rebuild.
"""
from __future__ import annotations

import math
import os
import sys

import numpy as np
import pytest
import warp as wp
from scipy.spatial.transform import Rotation

from dpdem_warp import shapes
from dpdem_warp.builder import ModelBuilder
from dpdem_warp.kernels import broad_phase as bp
from dpdem_warp.materials import Material
from dpdem_warp.simulator import SimulationError, Simulator

sys.path.insert(0, os.path.dirname(__file__))
from dem_scenes import RADIUS, assert_same_motion, effective_modulus, material  # noqa: E402


def pair_set(sim) -> set:
    """Unordered pairs {(i, j), i < j} of the current list; asserts each appears once."""
    c = sim.collision
    count, other = c.pairs.count.numpy(), c.pairs.other.numpy()
    pairs = []
    for i in np.flatnonzero(count):
        pairs += [(min(i, int(j)), max(i, int(j))) for j in other[i * c.M: i * c.M + count[i]]]
    assert len(pairs) == len(set(pairs)), "a pair is listed twice"
    return set(pairs)


def slot_of(sim, i, j) -> int:
    """The slot holding pair (i, j), -1 if none."""
    c = sim.collision
    count, other = c.pairs.count.numpy(), c.pairs.other.numpy()
    for a, b in ((i, j), (j, i)):
        for s in range(a * c.M, a * c.M + count[a]):
            if other[s] == b:
                return s
    return -1


# ----------------------------------------------------------------------------- the list itself


@pytest.fixture(scope="module")
def cloud():
    """300 small bodies (hulls and boxes of 0.15-0.6 m, random orientations, 10 % fixed) in a
    5 × 5 × 3 m region, and one fixed slab 30 × 30 × 0.6 m tilted by 20°, cutting through the
    region: its bounding sphere (r ≈ 21 m) holds every body, its box only those near its faces."""
    rng = np.random.default_rng(7)
    b = ModelBuilder(gravity=(0.0, 0.0, -9.81))
    m = b.add_material(material(restitution=1.0))
    pool = [shapes.box(rng.uniform(0.15, 0.6, 3), 0.02, name=f"box{k}") for k in range(4)]
    for k in range(4):
        p = rng.normal(size=(10, 3))
        pool.append(shapes.convex_hull(0.3 * p / np.linalg.norm(p, axis=1)[:, None], 0.02, name=f"hull{k}"))
    slab_rot = Rotation.from_rotvec(np.radians(20.0) * np.array([0.6, 0.8, 0.0]))
    slab = b.add_body(shapes.box((30.0, 30.0, 0.6), 0.05, name="slab"), m, position=(0.0, 0.0, 0.0),
                      orientation=slab_rot.as_quat(), kind="fixed", name="slab")
    n = 300
    pos = rng.uniform([-2.5, -2.5, -1.5], [2.5, 2.5, 1.5], size=(n, 3))
    kinds = np.where(rng.random(n) < 0.1, "fixed", "dynamic")
    for k in range(n):
        b.add_body(pool[rng.integers(len(pool))], m, position=pos[k],
                   orientation=Rotation.random(random_state=rng).as_quat(), kind=str(kinds[k]))
    model, state = b.finalize("cpu")
    sim = Simulator(model, state, reference_speed=1.0)
    return sim, slab


def brute_force_pairs(sim, large: int) -> set:
    """Every pair with at least one dynamic body whose bounding spheres come within the skin; for
    the large body, every body whose bounding sphere comes within the skin of its dilated
    oriented box (the box around P in its body frame, grown by its radius)."""
    model = sim.model
    x, q = sim.state.x.numpy(), sim.state.q.numpy()
    bound, dyn, skin = model.bounds, model.body_kind == 0, sim.skin
    n = model.n_bodies
    dist = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=2)
    near = dist < bound[:, None] + bound[None, :] + skin
    shape = model.shapes[int(model.body_shape_host[large])]
    v = np.asarray(shape.vertices)
    lo, hi = v.min(axis=0), v.max(axis=0)
    p = Rotation.from_quat(q[large]).inv().apply(x - x[large]) - 0.5 * (lo + hi)
    box_dist = np.linalg.norm(np.maximum(np.abs(p) - 0.5 * (hi - lo), 0.0), axis=1)
    near[large, :] = near[:, large] = box_dist < bound + shape.radius + skin
    static = np.triu(near & ~(dyn[:, None] | dyn[None, :]), 1)  # two non-dynamic bodies: never listed
    i, j = np.nonzero(np.triu(near, 1) & ~static)
    assert n == len(x)
    return set(zip(i.tolist(), j.tolist())), int(static.sum())


def test_pair_list_matches_brute_force(cloud):
    """The list is exactly the brute-force set: nothing missed (a missed pair is a missed contact)
    and nothing spurious (a sphere test on the slab, or a world-axes box of the tilted slab, would
    list every body here; pairs of two fixed bodies must be left out)."""
    sim, slab = cloud
    (expected, n_static), listed = brute_force_pairs(sim, slab), pair_set(sim)
    with_slab = {p for p in expected if slab in p}
    print(f"{len(expected)} pairs ({len(with_slab)} with the slab, of {sim.model.n_bodies - 1} bodies inside its "
          f"bounding sphere); {n_static} fixed-fixed pairs in range left out")
    assert n_static > 0  # the rule is exercised
    assert 10 < len(with_slab) < 0.5 * sim.model.n_bodies  # the box test discriminates here
    assert len(expected) > 300  # dense enough to fill several slots per body
    assert listed - expected == set(), f"spurious pairs {sorted(listed - expected)[:10]}"
    assert expected - listed == set(), f"missed pairs {sorted(expected - listed)[:10]}"


def test_large_body_is_not_hashed(cloud):
    """The slab is classified large and kept out of the grid's cell size (cell = 2 × the largest
    small bounding radius + skin, ~1 m; the slab's 21 m would make one cell of the whole cloud)."""
    sim, slab = cloud
    c, bounds = sim.collision, sim.model.bounds
    assert list(c.large_ids_host) == [slab]
    small = np.delete(bounds, slab)
    assert c.cell == pytest.approx(2.0 * small.max() + sim.skin, rel=1e-12)
    assert c.cell < 0.1 * bounds[slab]


# ----------------------------------------------------------------------------- rebuild triggers


def row_of_cubes(skin, interval, gap_beyond_skin):
    """Two 0.4 m cubes at rest (no gravity): bounding spheres `skin + gap_beyond_skin` apart, so
    they are not listed; positions stay fixed while stepping (no forces)."""
    b = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    m = b.add_material(material(restitution=1.0))
    cube = shapes.box((0.4, 0.4, 0.4), 0.02, name="cube")
    reach = 2.0 * cube.bounding_radius + skin + gap_beyond_skin
    b.add_body(cube, m, position=(0.0, 0.0, 0.0))
    b.add_body(cube, m, position=(reach, 0.0, 0.0))
    b.add_body(cube, m, position=(0.0, 5.0, 0.0))  # a bystander, so the median radius is a cube's
    model, state = b.finalize("cpu")
    return Simulator(model, state, reference_speed=1.0, skin=skin, rebuild_interval=interval)


def nudge(sim, body, dx):
    x = sim.state.x.numpy().copy()
    x[body, 0] += dx
    sim.state.x.assign(x)


SKIN = 0.1


def test_rebuild_after_interval():
    """A move of 0.4 skin (below the half-skin trigger) brings body 1 into range; the list made
    at the start serves rebuild_interval steps and the next step picks it up, not before."""
    interval = 10
    sim = row_of_cubes(SKIN, interval, 0.2 * SKIN)
    assert pair_set(sim) == set()
    nudge(sim, 1, -0.4 * SKIN)  # now 0.2 skin inside the listing range
    for k in range(interval):
        sim.step()
        assert pair_set(sim) == set(), f"list rebuilt early, at step {k + 1}"
    sim.step()
    assert pair_set(sim) == {(0, 1)}
    sim.check()


def test_every_list_serves_the_interval():
    """The list made at a rebuild within a run serves rebuild_interval steps too, as the first one
    does: steps 1-10 use the list made at the start, step 11 rebuilds, and a body nudged into
    range after it is picked up at step 21, not before."""
    interval = 10
    sim = row_of_cubes(SKIN, interval, 0.2 * SKIN)
    for _ in range(interval + 1):
        sim.step()
    assert pair_set(sim) == set()
    nudge(sim, 1, -0.4 * SKIN)  # into range, below the half-skin trigger
    for k in range(interval - 1):
        sim.step()
        assert pair_set(sim) == set(), f"list rebuilt early, at step {interval + 2 + k}"
    sim.step()
    assert pair_set(sim) == {(0, 1)}


def test_rebuild_sooner_when_a_body_moved_half_the_skin():
    """With a long interval: a move of 0.4 skin into range is not picked up on the next step (below
    the trigger), a further 0.2 skin (0.6 since the last rebuild) is, on the very next step; and a
    move of 0.6 skin out of range drops the pair on the next step."""
    sim = row_of_cubes(SKIN, 1000, 0.2 * SKIN)
    nudge(sim, 1, -0.4 * SKIN)  # 0.2 skin inside the listing range, moved 0.4 skin: no trigger
    sim.step()
    assert pair_set(sim) == set()
    nudge(sim, 1, -0.2 * SKIN)  # 0.6 skin since the last rebuild: trigger
    sim.step()
    assert pair_set(sim) == {(0, 1)}
    nudge(sim, 1, 0.6 * SKIN)  # 0.2 skin beyond the range again
    sim.step()
    assert pair_set(sim) == set()
    sim.check()


def test_a_pose_set_from_outside_is_checked_before_the_next_step():
    """Each step's integration checks the poses it writes; a pose set between steps (a user's
    script, a restart) is checked where the host hands the run back: at a direct step's start
    and at a captured block's. A cube teleported 1 mm into another (far past the skin trigger,
    out of the pair list) is repelled from the first step on, captured or not, and both runs
    end in the same state (without the block's check, its first step missed the contact)."""
    runs = []
    for use_graph in (False, True):
        sim = row_of_cubes(SKIN, 1000, 0.2 * SKIN)
        sim.use_graph, sim.block_steps = use_graph, 2
        x = sim.state.x.numpy().copy()
        x[1, 0] = x[0, 0] + 0.4 - 1e-3  # 0.4 m cubes (dilation included): 1 mm of overlap
        sim.state.x.assign(x)
        sim.run(2)
        assert pair_set(sim) == {(0, 1)}
        assert sim.state.v.numpy()[1, 0] > 0.0  # pushed apart
        runs.append(sim)
    assert_same_motion(*runs, device="cpu")


def closing_cubes(device, use_graph: bool, speed: float = 5.0, steps: int = 200, block: int | None = None):
    """Two 0.1 m cubes (r = 5 mm) in free space closing at 2 × 5 m/s, 10.2 cm of air apart and
    2 mm beyond the pair list's reach (bounding spheres + a 1 cm skin): the skin trigger fires
    after 16 steps, they touch after about 137 and bounce; blocks of `block` steps (the interval
    too; None: one block of `steps`), captured or launched step by step."""
    b = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    m = b.add_material(Material("soft ice", 917.0, 1e7, 0.3, friction=0.3, restitution=0.5))  # dt 62 µs
    cube = shapes.box((0.1, 0.1, 0.1), 0.005)
    b.add_body(cube, m, position=(-0.0975, 0.0, 0.0), velocity=(speed, 0.0, 0.0))
    b.add_body(cube, m, position=(0.0975, 0.0, 0.0), velocity=(-speed, 0.0, 0.0))
    model, state = b.finalize(device)
    block = block or steps
    sim = Simulator(model, state, reference_speed=2.0 * speed, skin=0.01, rebuild_interval=block,
                    block_steps=block, use_graph=use_graph)
    assert pair_set(sim) == set()
    sim.run(steps)
    return sim


def test_captured_block_rebuilds_at_the_skin_trigger(device, monkeypatch):
    """A captured block (CPU graphs here, CUDA graphs on a GPU) stops at the step where a body
    passes the skin trigger; the host rebuilds and launches the block again past the steps done,
    as direct launches rebuild within the step. Before the gate, the rebuild waited for the
    block's end: these cubes passed into each other unseen (3.8 cm of overlap, speed unchanged).
    Now both schedules bounce them (restitution 0.5) and end in the same state: on the CPU bit
    for bit, on CUDA to 1e-12 m (the order of the atomics differs), with the same listings. The
    trigger fires 9 times in the 200 steps: each stop is a rebuild and a launch of the same
    graph, with no direct step (until the twenty-first session the rest of the block ran as
    direct steps, 3.5 times a captured one's time in the 1e4 pile on the H100). In blocks of 40,
    a block after one launched again starts from its first step."""
    direct = closing_cubes(device, False)
    launched = []
    monkeypatch.setattr(Simulator, "_launch_step", lambda self, check=True: launched.append(check))
    for block in (200, 40):
        captured = closing_cubes(device, True, block=block)
        assert captured.steps_done == direct.steps_done == 200
        v = direct.state.v.numpy()
        assert v[0, 0] < -2.0 and v[1, 0] > 2.0  # they bounced
        assert_same_motion(direct, captured, device)
        assert captured.collision.n_rebuilds == 9 and launched == []
        assert int(captured.collision.lists_made.numpy()[0]) == int(direct.collision.lists_made.numpy()[0])


@pytest.mark.skipif(wp.get_cuda_device_count() == 0, reason="a race of a GPU's blocks: needs CUDA")
def test_the_skin_trigger_does_not_stop_the_step_that_raised_it():
    """The integration raises the skin flag as it checks the poses it writes; a captured step's
    kernels stop on a flag that only its first kernel sets (StepGate.halt). When they read the
    skin flag itself, the integration's blocks that started after one had raised it skipped their
    bodies in that step. 200,000 cubes apart from each other, all at 5 m/s, pass the trigger in
    the same step (about three waves of the integration's blocks on an H100, derived from
    ptxas's 88 registers, not measured), and captured and direct runs must agree to 1e-12 m.
    Whether it catches that race depends on the GPU's block timing: on an H200 it passed on the
    code with the race too (f4a8a96, twenty-second session), so there it holds the captured
    block's equivalence to direct steps at a skin trigger of many bodies, not the fix."""
    b = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    m = b.add_material(Material("soft ice", 917.0, 1e7, 0.3, friction=0.3, restitution=0.5))
    cube = shapes.box((0.1, 0.1, 0.1), 0.005)
    side = 450
    for k in range(200_000):
        b.add_body(cube, m, position=(0.5 * (k % side), 0.5 * (k // side), 0.0), velocity=(5.0, 0.0, 0.0))
    runs = []
    for use_graph in (False, True):
        model, state = b.finalize("cuda:0")
        sim = Simulator(model, state, reference_speed=10.0, skin=0.01, rebuild_interval=40, block_steps=40,
                        use_graph=use_graph)
        sim.run(40)
        runs.append(sim)
    assert runs[1].collision.n_rebuilds >= 1  # the trigger stopped the captured block
    assert_same_motion(*runs, device="cuda:0")


def test_captured_block_without_the_gate_warns(monkeypatch):
    """Where a driver cannot nest conditional nodes, the capture of the gated block fails: the
    Simulator warns and captures the block ungated (the rebuild then waits for the block's end,
    as before), with the history buffers' side as it was (the failed capture had flipped it)."""
    calls = {"n": 0}
    gated = Simulator._launch_captured_step

    def fail_second(self, gate, *step):
        calls["n"] += 1
        if gate and calls["n"] == 2:  # after one gated step, which flipped the side
            raise RuntimeError("nested conditional nodes unsupported (test)")
        gated(self, gate, *step)
    monkeypatch.setattr(Simulator, "_launch_captured_step", fail_second)
    with pytest.warns(UserWarning, match="rebuild gate"):
        late = closing_cubes("cpu", True)
    assert late.steps_done == 200 and late.collision.parity == 0
    v = late.state.v.numpy()
    assert v[0, 0] == 5.0 and v[1, 0] == -5.0  # unseen: the pair came with the rebuild at the block's end


# ----------------------------------------------------------------------------- history


THETA = 12.0  # [deg] incline; tan 12° = 0.21 < μ = 0.5: the block sticks, held by the tangential springs
MU = 0.5


def block_on_incline():
    """A 1 × 1 × 0.5 m block sticking on a fixed incline (8 × 3 × 1 m box tilted by THETA), plus a
    fixed 0.3 m cube 3 m away ('helper') that will be moved next to the block (never touching).
    The plane's bounding radius (4.3 m) is > 4 × the median (block, cube), so it is a large body
    and the block owns the (block, plane) pair; once the helper is listed by the block (a hashed
    partner, found before the large bodies) that pair moves from the block's slot 0 to slot 1."""
    rot = Rotation.from_euler("y", math.radians(THETA))
    R = rot.as_matrix()
    b = ModelBuilder(gravity=(0.0, 0.0, -9.81))
    m = b.add_material(material(restitution=0.5, friction=MU))
    plane = shapes.box((8.0, 3.0, 1.0), RADIUS, name="plane")
    block = shapes.box((1.0, 1.0, 0.5), RADIUS, name="block")
    helper = shapes.box((0.3, 0.3, 0.3), RADIUS, name="helper")
    b.add_body(plane, m, position=R @ np.array([0.0, 0.0, -0.5]), orientation=rot.as_quat(), kind="fixed", name="plane")
    kn = 4.0 / 3.0 * effective_modulus() * math.sqrt(RADIUS)
    delta = (900.0 * block.volume * 9.81 * math.cos(math.radians(THETA)) / 4.0 / kn) ** (2.0 / 3.0)
    b.add_body(block, m, position=R @ np.array([0.0, 0.0, 0.25 - delta]), orientation=rot.as_quat(), name="block")
    b.add_body(helper, m, position=R @ np.array([0.0, 0.0, 3.5]), orientation=rot.as_quat(), kind="fixed",
               name="helper")
    model, state = b.finalize("cpu")
    return Simulator(model, state, dt_factor=0.2, reference_speed=1.0)


def test_tangential_history_survives_rebuild():
    """Settle the block (it sticks), then move the helper next to it and force a rebuild: the pair
    changes slot, keeps its four sub-contacts' slip vectors, and the run continues exactly as an
    identical run without the rebuild. Dropping the history instead (control) makes the block
    slip by a visible amount, so the comparison can tell."""
    n_settle, n_after = 2000, 100  # the block is at rest after ~2000 steps (|v| ~ 1e-4 m/s)
    runs = {}
    for case in ("reference", "rebuild", "history dropped"):
        sim = block_on_incline()
        block, plane, helper = 1, 0, 2
        assert list(sim.collision.large_ids_host) == [plane]
        for _ in range(n_settle):
            sim.step()
        slot = slot_of(sim, block, plane)
        keys, slips = sim.collision.slot_history(slot)
        v_rest = np.linalg.norm(sim.state.v.numpy()[block])
        if case != "reference":
            # helper to 0.1 skin beyond the block's bounding sphere... inside the listing range
            x = sim.state.x.numpy().copy()
            bb = sim.model.bounds
            up = Rotation.from_euler("y", math.radians(THETA)).apply([0.0, 0.0, 1.0])
            x[helper] = x[block] + up * (bb[block] + bb[helper] + 0.5 * sim.skin)
            sim.state.x.assign(x)
            sim.collision.rebuild(sim.state, sim.bodies)
            new_slot = slot_of(sim, block, plane)
            assert slot_of(sim, block, helper) >= 0 and new_slot != slot, "the rebuild did not move the pair's slot"
            h = sim.collision.hist[sim.collision.parity]
            if case == "history dropped":
                for entries, none in ((h.v_count, 0), (h.e_head, -1)):
                    cnt = entries.numpy().copy()
                    cnt[new_slot] = none
                    entries.assign(cnt)
            else:
                k2, s2 = sim.collision.slot_history(new_slot)
                np.testing.assert_array_equal(k2, keys)
                np.testing.assert_array_equal(s2, slips)
        for _ in range(n_after):
            sim.step()
        sim.check()
        s = sim.state.numpy()
        k_end, s_end = sim.collision.slot_history(slot_of(sim, block, plane))
        runs[case] = dict(keys=keys, slips=slips, x=s["x"][block], k_end=k_end, s_end=s_end, v_rest=v_rest)
    ref, reb, drop = runs["reference"], runs["rebuild"], runs["history dropped"]
    # the block is held by friction: four vertex sub-contacts, slips of ~(m g sin θ / 4 / k_s)^(2/3);
    # the pair's other listed candidates did not touch and carry δ_s = 0
    slip_len = np.linalg.norm(ref["slips"], axis=1)
    assert (slip_len > 0).sum() == 4, ref["keys"][slip_len > 0]
    slip_len = slip_len[slip_len > 0]
    print(f"at the rebuild: |v| = {ref['v_rest']:.1e} m/s, slip {slip_len.min():.3e} .. {slip_len.max():.3e} m")
    assert ref["v_rest"] < 1e-3  # resting (it slid ~1 mm at ~0.03 m/s before the springs held)
    assert slip_len.min() > 1e-4
    # identical continuation: only the slot moved, so every number is the same to round-off
    np.testing.assert_array_equal(reb["k_end"], ref["k_end"])
    np.testing.assert_allclose(reb["s_end"], ref["s_end"], rtol=0.0, atol=1e-12 * slip_len.max())
    np.testing.assert_allclose(reb["x"], ref["x"], rtol=0.0, atol=1e-12)
    # with the history dropped the springs restart from zero and the block slides again, by about
    # one slip length (~1 mm) before they hold it: ~1e9 × the tolerance above
    drift = np.linalg.norm(drop["x"] - ref["x"])
    print(f"block displacement vs reference: rebuild {np.linalg.norm(reb['x'] - ref['x']):.1e} m, "
          f"history dropped {drift:.1e} m")
    assert drift > 1e-5


# ----------------------------------------------------------------------------- overflow


def star_of_cubes(spread):
    """Body 0 and five cubes around it at ±x, ±y, +z, bounding spheres `spread` apart (no contact
    for spread > 0)."""
    b = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    m = b.add_material(material(restitution=1.0))
    cube = shapes.box((0.4, 0.4, 0.4), 0.02, name="cube")
    d = 2.0 * cube.bounding_radius + spread
    for p in [(0, 0, 0), (d, 0, 0), (-d, 0, 0), (0, d, 0), (0, -d, 0), (0, 0, d)]:
        b.add_body(cube, m, position=p)
    return b.finalize("cpu")


def test_pair_overflow_at_construction():
    """Five partners for three slots: the Simulator refuses at once, naming the setting."""
    model, state = star_of_cubes(0.05 * SKIN)
    with pytest.raises(SimulationError, match=r"max_pairs_per_body=3") as err:
        Simulator(model, state, reference_speed=1.0, skin=SKIN, max_pairs_per_body=3)
    assert "5 potential partners" in str(err.value)


def test_pair_overflow_during_run():
    """The bodies start 3 m apart (no partners) and are moved together by hand: the
    rebuild triggered by the move overflows, and run() raises instead of truncating the list."""
    model, state = star_of_cubes(3.0)
    sim = Simulator(model, state, reference_speed=1.0, skin=SKIN, max_pairs_per_body=3, rebuild_interval=1000)
    sim.run(5)
    x = sim.state.x.numpy().copy()
    arm = x[1:] - x[0]
    x[1:] = x[0] + arm * ((2.0 * model.bounds[0] + 0.05 * SKIN) / np.linalg.norm(arm, axis=1))[:, None]
    sim.state.x.assign(x)
    with pytest.raises(SimulationError, match=r"max_pairs_per_body=3"):
        sim.run(5)


@wp.kernel
def angle_bounds(q: wp.array(dtype=wp.quatd), q_ref: wp.array(dtype=wp.quatd), out: wp.array(dtype=wp.float64)):
    i = wp.tid()
    out[i] = bp.rotation_angle_bound(q[i], q_ref[i])


def test_rotation_angle_bound_bounds_the_angle():
    """The motion check's rotation angle (broad_phase.rotation_angle_bound, 2 tan(θ/2)) is never
    below the true angle θ, since the listing's edge-direction bound (a_edge_motion's turn) and
    the point displacements rest on it, and is 2 tan(θ/2) to rounding (θ + θ³/12 + ...), so the
    check asks for lists hardly sooner than the angle would: random references and turns of 1e-6
    to 0.5 rad about random axes, q and -q alike. A chord 2 sin(θ/2) (below θ) fails the first
    assertion; the rtol 1e-9 covers the quaternion products' rounding (about 1e-16 rad over
    angles down to 1e-6)."""
    rng = np.random.default_rng(3)
    n = 2000
    ref = Rotation.random(n, random_state=rng)
    theta = 10.0 ** rng.uniform(-6.0, np.log10(0.5), n)
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1)[:, None]
    q = (Rotation.from_rotvec(theta[:, None] * axis) * ref).as_quat()
    q[::2] *= -1.0  # the same rotation
    out = wp.zeros(n, dtype=wp.float64, device="cpu")
    wp.launch(angle_bounds, n, [wp.array(q, dtype=wp.quatd, device="cpu"),
                                wp.array(ref.as_quat(), dtype=wp.quatd, device="cpu"), out], device="cpu")
    bound = out.numpy()
    assert (bound >= theta * (1.0 - 1e-9)).all()  # rounding of the quaternion products, 1e-16 rad
    # and is 2 tan(θ/2) itself, θ + θ³/12 + ..., so the check asks for lists no sooner than that
    assert np.allclose(bound, 2.0 * np.tan(0.5 * theta), rtol=1e-9, atol=0.0)
