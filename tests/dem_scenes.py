"""Small scenes and closed-form references shared by the contact-law and integrator tests.

Everything here is independent of the solver's internals: geometry is read from the public
ConvexShape fields (base polyhedron vertices in the body frame) and the state from State.numpy().
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from dpdem_warp import shapes
from dpdem_warp.builder import ModelBuilder
from dpdem_warp.generators import pour
from dpdem_warp.materials import Material
from dpdem_warp.simulator import Simulator

# ice-like material used throughout; r = 0.05 m dilation radius on 1 m blocks
RHO, YOUNG, POISSON, RADIUS = 900.0, 1.0e8, 0.3, 0.05
HERTZ_TC = 2.9432  # Hertz contact duration t_c = 2.9432 δ_max / v (elastic sphere on half-space)


def effective_modulus(young_a=YOUNG, nu_a=POISSON, young_b=YOUNG, nu_b=POISSON) -> float:
    """E* = 1 / ((1 - ν_a²)/E_a + (1 - ν_b²)/E_b) [Pa]."""
    return 1.0 / ((1.0 - nu_a**2) / young_a + (1.0 - nu_b**2) / young_b)


def hertz_impact(m_eff: float, speed: float, estar: float, rstar: float) -> dict:
    """Closed-form undamped Hertz impact: stiffness, peak overlap, peak force, duration."""
    kn = 4.0 / 3.0 * estar * math.sqrt(rstar)
    delta = (15.0 * m_eff * speed**2 / (16.0 * estar * math.sqrt(rstar))) ** 0.4
    return dict(kn=kn, delta_max=delta, f_max=kn * delta**1.5, t_c=HERTZ_TC * delta / speed)


def rotation_taking(a, b) -> Rotation:
    """The rotation taking unit direction a to unit direction b (minimal angle)."""
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-12:
        if c > 0:
            return Rotation.identity()
        perp = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return Rotation.from_rotvec(math.pi * perp / np.linalg.norm(perp))
    return Rotation.from_rotvec(axis / s * math.atan2(s, c))


def world_vertices(model, s: dict, body: int) -> np.ndarray:
    """Base-polyhedron vertices of `body` in the world frame (n, 3) [m]."""
    shape = model.shapes[int(model.body_shape_host[body])]
    R = Rotation.from_quat(s["q"][body]).as_matrix()
    return np.asarray(shape.vertices) @ R.T + s["x"][body]


def material(restitution=1.0, friction=0.3, name="ice") -> Material:
    return Material(name, density=RHO, young=YOUNG, poisson=POISSON, friction=friction, restitution=restitution)


# --------------------------------------------------------------------------- impacts


class VertexImpact:
    """A 1 m cube whose body diagonal points along -z falls at `speed` onto a box (top surface at
    z = 0; fixed by default, or free with `floor_kind="dynamic"`), no gravity: one vertex (a sphere
    of radius r) on a flat face, R* = r, m* = m (fixed floor) or m m_f / (m + m_f) (free floor),
    contact point on the line through both COMs (no torque).

    Overlap from positions: δ = r_cube + r_floor − (z of the cube's lowest base vertex − z of the
    floor's base top face)."""

    n_contacts = 1  # vertex sub-contacts that meet the floor together

    def cube_orientation(self) -> Rotation:
        """Orientation of the cube's input frame: the input diagonal (1,1,1) points straight down."""
        return rotation_taking((1.0, 1.0, 1.0), (0.0, 0.0, -1.0))

    def __init__(self, device, speed, restitution=1.0, steps_per_tc=50.0, gap=1.0e-4,
                 floor_size=(4.0, 4.0, 1.0), floor_kind="fixed"):
        b = ModelBuilder(gravity=(0.0, 0.0, 0.0))
        m = b.add_material(material(restitution))
        floor = shapes.box(floor_size, RADIUS, name="floor")
        cube = shapes.box((1.0, 1.0, 1.0), RADIUS, name="cube")
        b.add_body(floor, m, position=(0.0, 0.0, -0.5 * floor_size[2]), kind=floor_kind, name="floor")
        rot = self.cube_orientation()
        lowest = (np.asarray(cube.vertices) @ (rot.as_matrix() @ cube.rotation).T).min(axis=0)  # rel. to COM
        com_z = -lowest[2] + RADIUS + gap  # lowest point of the dilated cube `gap` above z = 0
        com_offset = rot.apply(np.array(cube.com))
        b.add_body(cube, m, position=(-com_offset[0], -com_offset[1], com_z - com_offset[2]),
                   orientation=rot.as_quat(), velocity=(0.0, 0.0, -speed), name="cube")
        self.model, self.state = b.finalize(device)
        self.speed = speed
        self.mass = float(self.model.mass[1])
        m_floor = float(self.model.mass[0])
        self.m_eff = self.mass if floor_kind == "fixed" else self.mass * m_floor / (self.mass + m_floor)
        # n equal vertex-on-face contacts in parallel act as one with n k_n (n E*)
        self.theory = hertz_impact(self.m_eff, speed, self.n_contacts * effective_modulus(), RADIUS)
        self.dt = self.theory["t_c"] / steps_per_tc
        self.sim = Simulator(self.model, self.state, dt=self.dt, reference_speed=speed, calibration_speed=speed)
        self.sim.collision.enable_diagnostics()  # sub-contact count per pair slot
        self.n_approach = int(math.ceil(gap / (speed * self.dt)))

    def overlap(self, s) -> float:
        floor_top = world_vertices(self.model, s, 0)[:, 2].max()
        return 2.0 * RADIUS - (world_vertices(self.model, s, 1)[:, 2].min() - floor_top)

    def run(self, duration_tc=1.6):
        """Step through the impact; per step: overlap at the start of the step, the force of that
        step on cube and floor, and after it the closing speed (cube minus floor, > 0 when
        separating) and the angular velocities of both bodies."""
        n = self.n_approach + int(math.ceil(duration_tc * self.theory["t_c"] / self.dt))
        rec = dict(delta=np.zeros(n), f_cube=np.zeros((n, 3)), f_floor=np.zeros((n, 3)), t_cube=np.zeros((n, 3)),
                   v_rel=np.zeros((n, 3)), w=np.zeros((n, 2, 3)), n_sub=np.zeros(n, dtype=int))
        for i in range(n):
            rec["delta"][i] = self.overlap(self.state.numpy())
            self.sim.step()
            s = self.state.numpy()
            rec["f_cube"][i], rec["f_floor"][i], rec["t_cube"][i] = s["f"][1], s["f"][0], s["t"][1]
            rec["v_rel"][i], rec["w"][i] = s["v"][1] - s["v"][0], s["w"]
            rec["n_sub"][i] = self.sim.collision.diag.count.numpy().max()
        self.sim.check()
        return rec


class FaceImpact(VertexImpact):
    """The same drop with the cube axis-aligned: its bottom face lands flat, and its four bottom
    base vertices (spheres of radius r) meet the floor together, four parallel sub-contacts."""

    n_contacts = 4

    def cube_orientation(self) -> Rotation:
        return Rotation.identity()


class VertexVertexImpact:
    """Two identical free cubes, body diagonals on the x axis, vertex against vertex, closing at
    `speed` (each moves at speed/2), no gravity, m* = m/2. The contact law carries a vertex-vertex
    contact by both vertices' sub-contacts, each Hertz with the vertex radius (R* = r, the choice
    that keeps the force field continuous across vertex/edge/face regions; see kernels/contact.py):
    two parallel contacts of k_n = 4/3 E* sqrt(r), i.e. Hertz theory with 2 E* and R* = r."""

    def __init__(self, device, speed, restitution=1.0, steps_per_tc=50.0, gap=1.0e-4):
        b = ModelBuilder(gravity=(0.0, 0.0, 0.0))
        m = b.add_material(material(restitution))
        cube = shapes.box((1.0, 1.0, 1.0), RADIUS, name="cube")
        self.tip = []
        for side in (-1.0, 1.0):
            # the left cube's diagonal points at +x, the right cube's at -x
            rot = rotation_taking((1.0, 1.0, 1.0), (-side, 0.0, 0.0))
            reach = np.abs(np.asarray(cube.vertices) @ (rot.as_matrix() @ cube.rotation).T)[:, 0].max()
            x_com = side * (reach + RADIUS + 0.5 * gap)
            com_offset = rot.apply(np.array(cube.com))
            b.add_body(cube, m, position=(x_com - com_offset[0], -com_offset[1], -com_offset[2]),
                       orientation=rot.as_quat(), velocity=(-side * 0.5 * speed, 0.0, 0.0))
        self.model, self.state = b.finalize(device)
        self.speed = speed
        self.mass = float(self.model.mass[0])
        self.theory = hertz_impact(0.5 * self.mass, speed, 2.0 * effective_modulus(), RADIUS)
        self.dt = self.theory["t_c"] / steps_per_tc
        self.sim = Simulator(self.model, self.state, dt=self.dt, reference_speed=speed, calibration_speed=speed)
        self.n_approach = int(math.ceil(gap / (speed * self.dt)))

    def overlap(self, s) -> float:
        a = world_vertices(self.model, s, 0)
        b = world_vertices(self.model, s, 1)
        return 2.0 * RADIUS - np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2).min()

    def run(self, duration_tc=1.6):
        n = self.n_approach + int(math.ceil(duration_tc * self.theory["t_c"] / self.dt))
        rec = dict(delta=np.zeros(n), f_right=np.zeros((n, 3)), f_left=np.zeros((n, 3)), v_rel=np.zeros(n),
                   w=np.zeros((n, 2, 3)))
        for i in range(n):
            rec["delta"][i] = self.overlap(self.state.numpy())
            self.sim.step()
            s = self.state.numpy()
            rec["f_left"][i], rec["f_right"][i] = s["f"][0], s["f"][1]
            rec["v_rel"][i] = s["v"][1][0] - s["v"][0][0]  # > 0: separating
            rec["w"][i] = s["w"]
        self.sim.check()
        return rec


def contact_window(delta: np.ndarray) -> tuple[float, float]:
    """Start and end of the contact, in steps, from the zero crossings of the sampled overlap
    (linear interpolation between samples): resolution far below one step."""
    idx = np.flatnonzero(delta > 0.0)
    if idx.size == 0 or idx[0] == 0 or idx[-1] == delta.size - 1:
        raise AssertionError("contact did not start and end inside the recorded window")
    if idx.size != idx[-1] - idx[0] + 1:
        raise AssertionError("contact opened and closed more than once")
    i0, i1 = idx[0], idx[-1]
    start = (i0 - 1) + (0.0 - delta[i0 - 1]) / (delta[i0] - delta[i0 - 1])
    end = i1 + delta[i1] / (delta[i1] - delta[i1 + 1])
    return float(start), float(end)


# --------------------------------------------------------------------------- sliding


class BlockOnPlane:
    """A 1×1×0.5 m block on a fixed 8×3×1 m box, both tilted by `theta` about y (so the local x
    axis points downhill), gravity -z. The block starts at its static normal overlap (the four
    bottom base vertices each carry m g cos θ / 4 as a Hertz vertex-on-face contact), with speed
    `v0` along local +x. Restitution 0.5 damps the normal vibrations."""

    G = 9.81

    def __init__(self, device, theta_deg=0.0, v0=0.0, friction=0.3, start_x=-2.5, dt_factor=0.2):
        theta = math.radians(theta_deg)
        self.theta, self.mu = theta, friction
        self.rot = Rotation.from_euler("y", theta)  # local x -> (cos θ, 0, -sin θ): downhill
        R = self.rot.as_matrix()
        b = ModelBuilder(gravity=(0.0, 0.0, -self.G))
        m = b.add_material(material(restitution=0.5, friction=friction))
        plane = shapes.box((8.0, 3.0, 1.0), RADIUS, name="plane")
        block = shapes.box((1.0, 1.0, 0.5), RADIUS, name="block")
        b.add_body(plane, m, position=R @ np.array([0.0, 0.0, -0.5]), orientation=self.rot.as_quat(), kind="fixed")
        self.mass = RHO * block.volume
        self.kn = 4.0 / 3.0 * effective_modulus() * math.sqrt(RADIUS)
        n_load = self.mass * self.G * math.cos(theta) / 4.0  # per bottom vertex
        self.delta_eq = (n_load / self.kn) ** (2.0 / 3.0)
        # micro-slip scale: tangential spring stretch at which one sub-contact reaches μ F_n
        self.k_s = self.kn / (2.0 * (1.0 + POISSON))
        self.slip_cap = (friction * n_load / self.k_s) ** (2.0 / 3.0)
        bottom = (np.asarray(block.vertices) @ block.rotation.T + block.com)[:, 2].min() - RADIUS  # input frame
        local = np.array([start_x, 0.0, -bottom - self.delta_eq])  # the input origin of the block, local frame
        b.add_body(block, m, position=R @ local, orientation=self.rot.as_quat(), velocity=R @ np.array([v0, 0.0, 0.0]))
        self.model, self.state = b.finalize(device)
        self.sim = Simulator(self.model, self.state, dt_factor=dt_factor, reference_speed=1.0)
        self.dt = self.sim.dt

    def local(self, vec):
        """World vector(s) in the plane's frame (x downhill, z normal)."""
        return np.asarray(vec) @ self.rot.as_matrix()

    def run(self, duration=None, stop=None):
        """Step for `duration` s (or until stop(u, v) is true); records time, downhill position
        u and velocity v of the block's COM and the normal force on it."""
        t, u, v, fn = [0.0], [], [], [0.0]
        s = self.state.numpy()
        u.append(self.local(s["x"][1])[0])
        v.append(self.local(s["v"][1])[0])
        n_max = int(math.ceil((duration or 10.0) / self.dt))
        for i in range(n_max):
            self.sim.step()
            s = self.state.numpy()
            t.append((i + 1) * self.dt)
            u.append(self.local(s["x"][1])[0])
            v.append(self.local(s["v"][1])[0])
            fn.append(self.local(s["f"][1])[2])
            if stop is not None and stop(u[-1], v[-1]):
                break
        self.sim.check()
        return np.array(t), np.array(u), np.array(v), np.array(fn)


# --------------------------------------------------------------------------- free rotation


def free_body(device, size, w_body, dt, orientation_euler=(0.3, -0.5, 1.1)):
    """A lone box (no gravity, no contacts) with body-frame angular velocity w_body [rad/s]."""
    b = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    # soft material: the simulator bounds dt by the contact stiffness even for a lone body
    m = b.add_material(Material("soft", density=RHO, young=1.0e6, poisson=POISSON))
    shape = shapes.box(size, RADIUS)
    rot_in = Rotation.from_euler("xyz", orientation_euler)
    body_to_world = rot_in * Rotation.from_matrix(shape.rotation)
    b.add_body(shape, m, orientation=rot_in.as_quat(), angular_velocity=body_to_world.apply(w_body))
    model, state = b.finalize(device)
    return model, state, Simulator(model, state, dt=dt, reference_speed=1.0)


def spin(model, state, sim, n_steps):
    """Run n_steps; return body-frame angular velocity (n+1, 3) and world angular momentum."""
    q, w = [state.q.numpy()[0].copy()], [state.w.numpy()[0].copy()]
    for _ in range(n_steps):
        sim.step()
        q.append(state.q.numpy()[0].copy())
        w.append(state.w.numpy()[0].copy())
    sim.check()
    R = Rotation.from_quat(np.array(q)).as_matrix()
    w_body = np.einsum("nji,nj->ni", R, np.array(w))
    inertia = model.inertia_host[0]
    L_world = np.einsum("nij,nj->ni", R, w_body * inertia)
    return w_body, L_world


def open_box(b, material: int, inner, t: float = 0.2, radius: float = 0.01) -> None:
    """Fixed floor and four walls (thickness t) around an inner box inner = (lx, ly, lz) [m] whose
    floor top is at z = 0, centred on x = y = 0."""
    lx, ly, lz = inner
    for size, at in [((lx + 2 * t, ly + 2 * t, t), (0, 0, -t / 2)), ((t, ly + 2 * t, lz), (-(lx + t) / 2, 0, lz / 2)),
                     ((t, ly + 2 * t, lz), ((lx + t) / 2, 0, lz / 2)), ((lx, t, lz), (0, -(ly + t) / 2, lz / 2)),
                     ((lx, t, lz), (0, (ly + t) / 2, lz / 2))]:
        b.add_body(shapes.box(size, radius), material, position=at, kind="fixed")


def mixed_kinds() -> list:
    """A 10 cm cube, a hexagonal prism and a random hull of 10 points (the pour tests' grains)."""
    return [shapes.box((0.1, 0.1, 0.1), 0.01), shapes.regular_prism(6, 0.06, 0.08, 0.01),
            shapes.convex_hull(np.random.default_rng(3).normal(0, 0.03, (10, 3)), 0.006)]


def assert_same_motion(a, b, device: str) -> None:
    """Two simulators ended in the same state (x, q, v, w): on the CPU bit for bit (same sums in the
    same order), on CUDA to 1e-12 (the atomics' order differs between runs)."""
    for k in ("x", "q", "v", "w"):
        sa, sb = getattr(a.state, k).numpy(), getattr(b.state, k).numpy()
        if device == "cpu":
            assert np.array_equal(sa, sb), k
        else:
            np.testing.assert_allclose(sa, sb, rtol=0, atol=1e-12, err_msg=k)


def falling_pour(device, **options):
    """300 mixed polyhedra dropped at 1 m/s into a 1.2 m box: impacts, sliding and rolling."""
    b = ModelBuilder()
    ice = b.add_material(Material("ice", 917.0, 1e7, 0.3, friction=0.3, restitution=0.3))
    inner = (1.2, 1.2, 1.0)
    open_box(b, ice, inner)
    pour(b, mixed_kinds(), ice, 300, inner, spacing=0.16, base_height=0.02, speed=1.0, seed=2)
    model, state = b.finalize(device)
    return Simulator(model, state, reference_speed=3.0, use_graph=False, **options)
