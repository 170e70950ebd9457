"""Whole-scene checks of the contact model: resting manifolds, edge crossings, energy
conservation of a frictionless gas, and a 1,000-body pour (SPEC §3, §5)."""
import math
import os
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dpdem_warp import shapes
from dpdem_warp.builder import ModelBuilder
from dpdem_warp.generators import pour
from dpdem_warp.materials import Material
from dpdem_warp.simulator import Simulator

sys.path.insert(0, os.path.dirname(__file__))
from dem_scenes import mixed_kinds, open_box  # noqa: E402


def kinetic_energy(model, s, bodies=None):
    """Translational + rotational kinetic energy [J] of the dynamic bodies."""
    dyn = model.body_kind == 0 if bodies is None else bodies
    R = Rotation.from_quat(s["q"][dyn]).as_matrix()
    wb = np.einsum("nji,nj->ni", R, s["w"][dyn])
    return 0.5 * float((model.mass[dyn] * np.sum(s["v"][dyn] ** 2, 1)).sum() + np.sum(model.inertia_host[dyn] * wb**2))


def closed_box(b, mat, inner, wall=0.2, radius=0.01):
    """Six fixed walls around a box of inner size `inner` centred on the origin."""
    lx, ly, lz = inner
    t = wall
    for size, at in [((lx + 2 * t, ly + 2 * t, t), (0, 0, -(lz + t) / 2)), ((lx + 2 * t, ly + 2 * t, t), (0, 0, (lz + t) / 2)),
                     ((t, ly + 2 * t, lz), (-(lx + t) / 2, 0, 0)), ((t, ly + 2 * t, lz), ((lx + t) / 2, 0, 0)),
                     ((lx, t, lz), (0, -(ly + t) / 2, 0)), ((lx, t, lz), (0, (ly + t) / 2, 0))]:
        b.add_body(shapes.box(size, radius), mat, position=at, kind="fixed")


def test_cube_dropped_face_down_comes_to_rest_flat(device):
    """A tilted, spinning cube dropped onto a fixed slab lands on an edge, falls flat and rests on
    its four-vertex manifold: no rocking, no drift, kinetic energy decaying to rounding."""
    b = ModelBuilder()
    m = b.add_material(Material("ice", 900.0, 1e7, 0.3, friction=0.3, restitution=0.5))
    b.add_body(shapes.box((3.0, 3.0, 0.5), 0.02), m, position=(0, 0, -0.25), kind="fixed")
    cube = shapes.box((0.5, 0.5, 0.5), 0.02)
    drop = 0.2
    b.add_body(cube, m, position=(0.1, 0.05, 0.25 + drop), orientation=Rotation.from_rotvec([0.05, 0.03, 0.2]).as_quat(),
               velocity=(0.3, 0.0, 0.0), angular_velocity=(0.5, -0.3, 1.0))
    model, state = b.finalize(device)
    sim = Simulator(model, state, reference_speed=2.0)
    e_drop = model.mass[1] * 9.81 * drop
    sim.run(int(6.0 / sim.dt))  # lands, bounces, settles
    ke, xy, tilt = [], [], []
    for _ in range(80):
        sim.run(50)
        s = state.numpy()
        ke.append(kinetic_energy(model, s))
        xy.append(s["x"][1][:2].copy())
        z_body = Rotation.from_quat(s["q"][1]).as_matrix()[:, 2]
        tilt.append(math.asin(min(1.0, np.linalg.norm(np.cross(z_body, [0.0, 0.0, 1.0])))))
    ke = np.array(ke)
    # the thresholds; a rocking or ringing cube (no manifold, no tangential damping)
    # keeps ke/e_drop near 1e-4 and tilts of 1e-4..1e-3 rad
    assert max(tilt) < 1e-4
    assert ke.max() < 1e-8 * e_drop
    # never growing: the decaying ringing's envelope (peak of each 500-step window) never rises,
    # up to rounding of the energy itself
    peaks = ke.reshape(8, 10).max(axis=1)
    assert np.all(peaks[1:] <= peaks[:-1] * (1.0 + 1e-6) + 1e-24 * e_drop)
    # no drift: the rest position stays put to 1e-9 m over the last 4,000 steps
    assert np.linalg.norm(xy[-1] - xy[0]) < 1e-9
    # static equilibrium: the slab carries the weight exactly (rounding of float64 sums)
    assert state.numpy()["f"][0][2] == pytest.approx(-model.mass[1] * 9.81, rel=1e-9)


def crossing_boxes(device, offset):
    """Box A with a top edge along x, box B above it with a bottom edge along y, pressed together
    by 2 mm at a point shifted by `offset` along both edges."""
    b = ModelBuilder(gravity=(0, 0, 0))
    m = b.add_material(Material("ice", 900.0, 1e8, 0.3, friction=0.3, restitution=0.5))
    box = shapes.box((0.4, 1.0, 0.4), 0.02)
    h = 0.18 * math.sqrt(2.0)  # COM to the base polyhedron's edge when the square section stands on a corner
    qa = Rotation.from_rotvec([math.pi / 4, 0, 0]) * Rotation.from_rotvec([0, 0, math.pi / 2])  # long edge along x, on top
    qb = Rotation.from_rotvec([0, math.pi / 4, 0])  # long edge along y, at the bottom
    gap = 2 * 0.02 - 0.002  # distance between the two base edges: 2 mm overlap of the 2 cm dilations
    b.add_body(box, m, position=(-offset[0], 0.0, -h), orientation=qa.as_quat())
    b.add_body(box, m, position=(0.0, -offset[1], h + gap), orientation=qb.as_quat())
    model, state = b.finalize(device)
    sim = Simulator(model, state, dt=1e-6)
    sim.collision.enable_diagnostics()
    state.f.zero_()
    state.t.zero_()
    sim.collision.contact(sim.bodies, sim.law)
    return model, state, sim


@pytest.mark.parametrize("offset", [(0.0, 0.0), (0.15, -0.2)])
def test_edge_on_edge_crossing(device, offset):
    gap_between_edges = 2 * 0.02 - 0.002
    """One edge-edge sub-contact: force along the common normal (z), of the crossed-cylinder Hertz
    magnitude 4/3 E* sqrt(r) δ^1.5 (equal radii: R* = r), action = reaction, torques balanced."""
    model, state, sim = crossing_boxes(device, offset)
    d = sim.collision.diag
    assert int(d.count.numpy().sum()) == 1
    s = state.numpy()
    fa, fb = s["f"][0], s["f"][1]
    estar = 1.0 / (2 * (1 - 0.3**2) / 1e8)
    expect = 4.0 / 3.0 * estar * math.sqrt(0.02) * 0.002**1.5
    # float64 geometry: rounding of rotated vertices (~1e-16 m) on a 2 mm overlap
    assert fb[2] == pytest.approx(expect, rel=1e-9)
    assert np.linalg.norm(fb[:2]) < 1e-9 * expect  # along the common normal
    assert np.allclose(fa, -fb, rtol=0, atol=1e-12 * expect)
    # torque balance about the origin: internal forces exert no net moment (exact up to rounding)
    net = s["t"][0] + s["t"][1] + np.cross(s["x"][0], fa) + np.cross(s["x"][1], fb)
    assert np.linalg.norm(net) < 1e-12 * expect
    # the force acts at the crossing (x = 0, y = 0, middle of the overlap): B's torque is (c - x_B) × F
    c = np.array([0.0, 0.0, 0.5 * gap_between_edges])
    assert np.allclose(s["t"][1], np.cross(c - s["x"][1], fb), rtol=0, atol=1e-6 * expect)


def test_frictionless_gas_conserves_energy(device):
    """300 undamped, frictionless dilated polyhedra (cubes, hexagonal prisms, slabs) in a closed box,
    no gravity, at the default time step: total energy (kinetic + contact elastic) within 1 % over
    1e4 steps and no systematic upward drift."""
    rng = np.random.default_rng(1)
    b = ModelBuilder(gravity=(0, 0, 0))
    m = b.add_material(Material("g", 1000.0, 1e7, 0.3, friction=0.0, restitution=1.0))
    size = 1.6
    closed_box(b, m, (size, size, size))
    kinds = [shapes.box((0.1, 0.1, 0.1), 0.01), shapes.regular_prism(6, 0.06, 0.08, 0.01), shapes.box((0.14, 0.1, 0.05), 0.008)]
    grid = np.arange(-size / 2 + 0.1, size / 2 - 0.1 + 1e-9, 0.2)
    sites = np.array(np.meshgrid(grid, grid, grid)).reshape(3, -1).T
    rng.shuffle(sites)
    for p in sites[:300]:
        s = kinds[rng.integers(3)]
        q = Rotation.random(random_state=rng)
        b.add_body(s, m, position=p - q.apply(np.array(s.com)), orientation=q.as_quat(), velocity=rng.normal(0, 1, 3),
                   angular_velocity=rng.normal(0, 10, 3))
    model, state = b.finalize(device)
    sim = Simulator(model, state, reference_speed=4.0)
    sim.collision.enable_diagnostics()

    def total():
        return kinetic_energy(model, state.numpy()) + float(sim.collision.diag.energy.numpy().sum())

    sim.step()
    e0 = total()
    rel = []
    for _ in range(50):
        sim.run(200)
        rel.append(total() / e0 - 1.0)
    rel = np.array(rel)
    print("gas energy error: max %.2e, last %.2e" % (np.abs(rel).max(), rel[-1]))
    # the 1 %; measured 0.6 % (the hand-over between feature families is conservative,
    # only hard switches of rarer kinds remain); the pre-weighting contact law drifted 2-4 %
    assert np.abs(rel).max() < 0.01
    # a step-after-step upward drift makes nearly every sample larger than the one before
    assert np.mean(np.diff(rel) > 0) < 0.8


def test_pour_of_1000_bodies_settles(device):
    """1,000 mixed polyhedra poured into an open box settle: no NaN (run() raises), kinetic energy
    bounded by the potential energy released, everything inside the box, at rest at the end."""
    b = ModelBuilder()
    ice = b.add_material(Material("ice", 917.0, 1e7, 0.3, friction=0.3, restitution=0.3))
    inner = (5.4, 5.4, 0.5)
    lx, ly, lz = inner
    open_box(b, ice, inner)
    pour(b, mixed_kinds(), ice, 1000, inner, spacing=0.175, base_height=0.05, speed=0.2, seed=5)
    model, state = b.finalize(device)
    sim = Simulator(model, state, reference_speed=2.5)
    dyn = model.body_kind == 0
    s = state.numpy()
    z0 = s["x"][dyn, 2].copy()
    ke0 = kinetic_energy(model, s)
    ke_max = 0.0
    for _ in range(10):
        sim.run(int(0.08 / sim.dt))
        s = state.numpy()
        ke = kinetic_energy(model, s)
        released = float((model.mass[dyn] * 9.81 * (z0 - s["x"][dyn, 2])).sum())
        ke_max = max(ke_max, ke)
        print("pour t=%.2f s  kinetic %.3g J" % (sim.time, ke))
        # energy cannot come from nowhere: kinetic ≤ initial kinetic + potential released
        assert ke <= ke0 + released
    x = s["x"][dyn]
    r = model.bounds[dyn]
    # inside the walls (COM within the inner box; a body can lean on a wall by its dilation)
    assert np.all(np.abs(x[:, 0]) < lx / 2) and np.all(np.abs(x[:, 1]) < ly / 2)
    assert np.all(x[:, 2] > 0.0) and np.all(x[:, 2] < lz + 10 * r)
    # settled: the remaining kinetic energy is a small fraction of the peak of the fall
    assert ke < 1e-2 * ke_max


@pytest.mark.parametrize("tilt", [0.01, 0.03])
def test_tilted_face_impact_conserves_energy(device, tilt):
    """A frictionless, undamped cube lands on a face with a small tilt (its raised vertices inside
    the hand-over band of the weights), spinning: the weighted law with the analytic couple of the
    weight's gradient is conservative, so the energy after the bounce equals the energy before."""
    b = ModelBuilder(gravity=(0, 0, 0))
    m = b.add_material(Material("g", 1000.0, 1e7, 0.3, friction=0.0, restitution=1.0))
    b.add_body(shapes.box((2, 2, 0.2), 0.01), m, position=(0, 0, -0.1), kind="fixed")
    cube = shapes.box((0.1, 0.1, 0.1), 0.01)
    b.add_body(cube, m, position=(0, 0, 0.09), orientation=Rotation.from_rotvec([tilt, 0.4 * tilt, 0]).as_quat(),
               velocity=(0.2, 0, -1), angular_velocity=(0, 0, 3.0))
    model, state = b.finalize(device)
    sim = Simulator(model, state, reference_speed=4.0)
    e0 = kinetic_energy(model, state.numpy())
    sim.run(3000)  # approach, bounce, leave
    rel = kinetic_energy(model, state.numpy()) / e0 - 1.0
    # measured 2e-6..5e-6 (time-integration error); without the couple 2e-4 at tilt 0.01, with
    # its sign flipped 1e-3
    assert abs(rel) < 2e-5
