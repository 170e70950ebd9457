"""Virtual material tests of bonded specimens (issue 3, item 7): three-point bending and uniaxial
tension / compression of a beam built by the same sheet generator and bond code as the scenes,
reporting the macroscopic Young's modulus, flexural strength and tensile (compressive) strength
that given bond parameters produce; and the bisection that answers "which σ_t gives a flexural
strength of X for this mesh".

The tests are explicit dynamic runs of the ordinary Simulator, made quasi-static:
* displacement control through stiff springs (AnchorPhase) from body points to targets that
  accelerate smoothly to a constant speed by ω₁t = ``omega_t_ramp`` (ω₁ the specimen's first
  mode) and reach the estimated peak at ω₁t = ``omega_t_peak`` (defaults 10 and 60: the inertial
  and drag share of the measured load is then ≈ 2ζ₁/(ω₁ t) < 0.5%);
* a light mass-proportional drag (DragPhase, damping ratio ``drag_ratio`` = 0.1 of the first
  mode) on top of the bonds' own damping, so that the start-up transient decays before the peak.
ω₁ is estimated from beam theory with E = D11 (bending: simply supported, π²/S² sqrt(EI/μ);
axial: fixed-fixed, π/L sqrt(EA/μ)).

Line supports and line loads: the cells crossing the line x = x0 get a spring (or load) at the
point (x0, middle of the cell's chord, z) with stiffness proportional to the chord length, so
the line acts uniformly across the width whatever the mesh.

Strengths are taken at the FIRST bond-point failure (the onset of fracture, interpolated between
samples to the failing step): the model is elastic-brittle, and after the first failure the load
record is dominated by the dynamic release (a post-failure load spike is inertia, not strength).
The maximum of the recorded load is reported too (peak_load / peak_stress).

Bending (span S between the support lines at x_s = cell/2 from the ends, on the bottom face;
load line at mid-span on the top face): load F = force of the loading springs, deflection w = load
points' mean downward displacement minus the support points'. Flexural strength 3 F S /
(2 W h²) at first failure; flexural modulus E_f = (dF/dw) S³ / (48 I) from a straight-line fit for F <= F_max/2
(Euler–Bernoulli, no shear correction: for S/h = 10 the shear deflection adds ≈ 1%·D11/D22).
Uniaxial: the cells on the line x = cell/2 are pinned (x, y, z), those on x = L − cell/2 pulled
(pushed) along x and held in y, z; stress = end force / (W h); strain from the mean x
displacement of the cells crossing the gauge lines x = L/4 and 3L/4.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from .bonds import BondMaterial, BondSet
from .builder import ModelBuilder
from .ice_sheet import add_sheet
from .kernels import bond as kb
from .materials import Material
from .sheet import hex_sheet, square_sheet, voronoi_sheet
from .simulator import Simulator


class CalibrationError(RuntimeError):
    """A virtual test that did not reach a result (no failure, bracket not found)."""


# ----------------------------------------------------------------------------- phases


class AnchorPhase:
    """Springs from body points to moving targets, and prescribed (ramped) forces, per anchor.

    specs: list of dicts with ``body`` and optional ``point`` (world, at the build pose; default
    the body's centre), ``stiffness`` (kx, ky, kz) [N/m], ``damping`` [N s/m], ``velocity`` of the
    target [m/s], ``force0`` [N], ``force_rate`` [N/s]. The targets start at the points, at rest,
    and accelerate to their velocity over ramp_time [s]. Time is the Simulator's step × dt.
    """

    def __init__(self, model, state, specs: list[dict], ramp_time: float = 0.0):
        self.model = model
        dev = model.device
        n = len(specs)
        x = state.x.numpy()
        q = state.q.numpy()
        from scipy.spatial.transform import Rotation

        body = np.array([s["body"] for s in specs], dtype=np.int32)
        pw = np.array([s.get("point", x[s["body"]]) for s in specs], dtype=float).reshape(n, 3)
        R = Rotation.from_quat(q[body])
        pb = R.apply(pw - x[body], inverse=True)

        def col(key):
            return np.array([s.get(key, (0.0, 0.0, 0.0)) for s in specs], dtype=float).reshape(n, 3)

        a = kb.Anchors()
        a.body = wp.array(body, dtype=wp.int32, device=dev)
        a.point = wp.array(pb, dtype=wp.vec3d, device=dev)
        a.target = wp.array(pw, dtype=wp.vec3d, device=dev)
        a.velocity = wp.array(col("velocity"), dtype=wp.vec3d, device=dev)
        a.stiffness = wp.array(col("stiffness"), dtype=wp.vec3d, device=dev)
        a.damping = wp.array(col("damping"), dtype=wp.vec3d, device=dev)
        a.force0 = wp.array(col("force0"), dtype=wp.vec3d, device=dev)
        a.force_rate = wp.array(col("force_rate"), dtype=wp.vec3d, device=dev)
        a.out = wp.zeros(n, dtype=wp.vec3d, device=dev)
        self.anchors, self.n = a, n
        self.body, self.point_body, self.point0 = body, pb, pw
        self.ramp_time = float(ramp_time)
        k = col("stiffness").max(axis=1)
        dyn = model.body_kind[body] == 0
        mass, i_min = model.mass[body], model.inertia_host[body].min(axis=1)
        lam = np.bincount(body[dyn], (k * (1.0 / mass + np.einsum("ij,ij->i", pb, pb) / i_min))[dyn],
                          minlength=model.n_bodies)
        self._dt = 1.0 / math.sqrt(lam.max()) if (lam > 0).any() else math.inf

    def apply(self, sim) -> None:
        wp.launch(kb.anchor_forces, self.n, [sim.bodies, self.anchors, sim.step_counter, sim.dt, self.ramp_time],
                  device=self.model.device)

    def time_step_limit(self, sim=None) -> float:
        return self._dt

    def forces(self) -> np.ndarray:
        """Force each anchor applied to its body in the last step (world) [N]."""
        return self.anchors.out.numpy()

    def points(self, state) -> np.ndarray:
        """Current world positions of the anchor points [m]."""
        from scipy.spatial.transform import Rotation

        x, q = state.x.numpy(), state.q.numpy()
        return x[self.body] + Rotation.from_quat(q[self.body]).apply(self.point_body)


class DragPhase:
    """Mass-proportional drag −α m v, −α I ω on every dynamic body (dynamic relaxation)."""

    def __init__(self, model, alpha: float):
        self.model = model
        self.alpha = wp.array([float(alpha)], dtype=wp.float64, device=model.device)
        self._alpha = float(alpha)

    def set_alpha(self, alpha: float) -> None:
        self._alpha = float(alpha)
        self.alpha.assign(np.array([self._alpha]))

    def apply(self, sim) -> None:
        wp.launch(kb.body_drag, self.model.n_bodies, [sim.bodies, self.model.inertia, self.alpha],
                  device=self.model.device)

    def time_step_limit(self, sim=None) -> float:
        return 1.0 / self._alpha if self._alpha > 0 else math.inf


# ----------------------------------------------------------------------------- specimens


@dataclass
class Specimen:
    """A bonded beam: builder-side objects and the mesh. x along the length from 0 to L, y
    across the width from 0 to W, z through the thickness (z_bottom .. z_bottom + h)."""

    builder: ModelBuilder
    tess: object
    elements: object
    bonds: BondSet
    length: float
    width: float
    thickness: float
    cell_size: float
    bond_precision: str = kb.DEFAULT_PRECISION  # BondSet.finalize precision of the bond kernel


def build_specimen(material: BondMaterial, placement: str = "moment", mesh: str = "square",
                   length: float = 6.0, width: float = 1.0, thickness: float = 1.0, cell_size: float = 1.0,
                   seed: int = 0, radius: float | None = None, density: float = 900.0,
                   contact_young: float | None = None, friction: float = 0.3,
                   bond_precision: str = kb.DEFAULT_PRECISION) -> Specimen:
    """Beam L × W × h cut by the sheet generator (mesh = square | hex | voronoi) into bonded
    elements of dilation radius r (default 2% of the cell size); bond_precision: 'mixed' (default)
    or 'float64' (BondSet.finalize)."""
    gens = {"square": lambda: square_sheet(length, width, thickness, cell_size, z_bottom=-0.5 * thickness),
            "hex": lambda: hex_sheet(length, width, thickness, cell_size, z_bottom=-0.5 * thickness),
            "voronoi": lambda: voronoi_sheet(length, width, thickness, cell_size, seed, z_bottom=-0.5 * thickness)}
    if mesh not in gens:
        raise ValueError(f"mesh={mesh!r} must be one of {sorted(gens)}")
    tess = gens[mesh]()
    b = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    m = b.add_material(Material("ice", density, contact_young or material.young, material.poisson,
                                friction=friction, restitution=0.5))
    r = 0.02 * cell_size if radius is None else radius
    els = add_sheet(b, tess, r, m)
    bonds = BondSet.from_sheet(b, tess, els.body_ids, material, placement)
    return Specimen(b, tess, els, bonds, length, width, thickness, cell_size, bond_precision)


def line_chords(tess, x0: float):
    """Cells crossed by the line x = x0: list of (cell, y of the chord's middle, chord length).
    A line through vertices is nudged by 1e-9 of the sheet size (so an edge on the line counts once)."""
    xs = np.concatenate([c[:, 0] for c in tess.cells])
    span = xs.max() - xs.min()
    while np.abs(xs - x0).min() < 1e-10 * span:
        x0 -= 1e-9 * span
    out = []
    for c, poly in enumerate(tess.cells):
        if not (poly[:, 0].min() < x0 < poly[:, 0].max()):
            continue
        a, b = poly, np.roll(poly, -1, axis=0)
        cross = (a[:, 0] - x0) * (b[:, 0] - x0) < 0
        t = (x0 - a[cross, 0]) / (b[cross, 0] - a[cross, 0])
        y = a[cross, 1] + t * (b[cross, 1] - a[cross, 1])
        out.append((c, 0.5 * (y.min() + y.max()), float(y.max() - y.min())))
    return out, x0


def _line_anchors(spec: Specimen, x0: float, z: float, stiffness, velocity=(0.0, 0.0, 0.0)):
    """Anchor specs for a line across the width at x0, height z; stiffness per unit width [N/m/m]."""
    chords, x0 = line_chords(spec.tess, x0)
    out = []
    for c, y, length in chords:
        out.append(dict(body=int(spec.elements.body_ids[c]), point=(x0, y, z),
                        stiffness=tuple(length * np.asarray(stiffness, float)), velocity=tuple(velocity),
                        weight=length))
    return out


def _ensure_mean_mass(spec: Specimen):
    vol = np.array([s.volume for s in spec.elements.shapes])[spec.elements.shape_of_cell]
    return float(np.sum(vol) * spec.builder.materials.materials[0].density)


def _run_quasi_static(spec: Specimen, device, anchors, omega1: float, t_peak: float, t_max: float,
                      measure, drag_ratio: float, ramp_time: float, dt_factor: float, samples: int,
                      log_capacity: int | None = None, use_graph: bool = True):
    """Build and run; measure(sim, phases) -> (load, displacement) per sample. Stops when the load
    fell below half its peak after a failure, or at t_max."""
    model, state = spec.builder.finalize(device)
    bond_phase = spec.bonds.finalize(model, log_capacity=log_capacity, precision=spec.bond_precision)
    for a in anchors:
        a.pop("weight", None)
    anchor_phase = AnchorPhase(model, state, anchors, ramp_time=ramp_time)
    drag = DragPhase(model, 2.0 * drag_ratio * omega1)
    sim = Simulator(model, state, dt_factor=dt_factor, phases=[bond_phase, anchor_phase, drag],
                    reference_speed=1.0, block_steps=2, use_graph=use_graph)
    n_total = int(math.ceil(t_max / sim.dt))
    every = max(2, 2 * (int(t_peak / sim.dt / samples) // 2))
    sim.block_steps = every
    rec_t, rec_f, rec_u, first_fail = [], [], [], None
    peak = 0.0
    while sim.steps_done < n_total:
        sim.run(every)
        new = bond_phase.drain(sim)
        f, u = measure(sim, anchor_phase)
        rec_t.append(sim.time)
        rec_f.append(f)
        rec_u.append(u)
        if first_fail is None and len(new["step"]):
            first_fail = dict(step=int(new["step"][0]), time=float(new["time"][0]), mode=int(new["mode"][0]),
                              bond=int(new["bond"][0]), sample=len(rec_f) - 1)
            first_fail["load"] = _extrapolate(rec_t[:-1], rec_f[:-1], first_fail["time"])
            first_fail["disp"] = _extrapolate(rec_t[:-1], rec_u[:-1], first_fail["time"])
        peak = max(peak, abs(f))
        if first_fail is not None and abs(f) < 0.5 * peak:
            break
    return dict(t=np.array(rec_t), load=np.array(rec_f), disp=np.array(rec_u), first_failure=first_fail,
                broken=bond_phase.broken_counts(), dt=sim.dt, steps=sim.steps_done, log=bond_phase.log,
                n_elements=model.n_bodies, n_bonds=bond_phase.n_bonds)


def _extrapolate(t, y, t_at):
    """Linear extrapolation of the last two samples (t, y) to t_at (the load at a failure that
    happened between two samples of a linear ramp)."""
    if len(t) == 0:
        return 0.0
    if len(t) == 1:
        return float(y[-1] * t_at / t[-1]) if t[-1] > 0 else float(y[-1])
    return float(y[-1] + (y[-1] - y[-2]) / (t[-1] - t[-2]) * (t_at - t[-1]))


def _elastic_slope(load, disp, ref, n_pre):
    """Slope of load vs displacement over the pre-failure samples (first n_pre) between 10% and
    50% of ref (the load at first failure)."""
    load, disp = load[:n_pre], disp[:n_pre]
    sel = (np.abs(load) <= 0.5 * abs(ref)) & (np.abs(load) >= 0.1 * abs(ref))
    if sel.sum() < 3:
        sel = np.abs(load) <= 0.5 * abs(ref)
    if sel.sum() < 2:
        return float("nan")
    return float(np.polyfit(disp[sel], load[sel], 1)[0])


def three_point_bending(material: BondMaterial, placement: str = "moment", mesh: str = "square",
                        length: float = 6.0, width: float = 1.0, thickness: float = 1.0, cell_size: float = 1.0,
                        seed: int = 0, radius: float | None = None, density: float = 900.0, device: str = "cpu",
                        omega_t_peak: float = 60.0, omega_t_ramp: float = 10.0, drag_ratio: float = 0.1, dt_factor: float = 0.5,
                        samples: int = 200, support_stiffness: float = 20.0,
                        bond_precision: str = kb.DEFAULT_PRECISION) -> dict:
    """Virtual three-point bending (module docstring). support_stiffness: spring stiffness of each
    line (support or loader) in units of the beam's bending stiffness 48 D11 I / S³.
    Returns E_flex [Pa], flexural_strength [Pa], peak_load [N], first-failure data and the curve."""
    spec = build_specimen(material, placement, mesh, length, width, thickness, cell_size, seed, radius, density,
                          bond_precision=bond_precision)
    L, W, h = length, width, thickness
    xs = 0.5 * cell_size
    S = L - 2 * xs
    I = W * h**3 / 12.0
    d11 = material.d11
    k_beam = 48.0 * d11 * I / S**3
    mu = _ensure_mean_mass(spec) / L
    omega1 = math.pi**2 / S**2 * math.sqrt(d11 * I / mu)
    f_est = material.sigma_t * 2.0 * W * h**2 / (3.0 * S) * (3.0 if placement == "corners" else 1.0)
    t_peak = omega_t_peak / omega1
    t_ramp = omega_t_ramp / omega1
    speed = (f_est / k_beam) / (t_peak - 0.5 * t_ramp)
    k_line = support_stiffness * k_beam / W
    zb, zt = -0.5 * h, 0.5 * h
    sup_l = _line_anchors(spec, xs, zb, (k_line, 1e-3 * k_line, k_line))
    sup_r = _line_anchors(spec, L - xs, zb, (0.0, 1e-3 * k_line, k_line))
    load = _line_anchors(spec, 0.5 * L, zt, (0.0, 0.0, k_line), velocity=(0.0, 0.0, -speed))
    n_sup = len(sup_l) + len(sup_r)
    w_sup = np.array([a["weight"] for a in sup_l + sup_r])
    w_load = np.array([a["weight"] for a in load])
    anchors = sup_l + sup_r + load

    def measure(sim, ap):
        f = ap.forces()
        p = ap.points(sim.state) - ap.point0
        force = -float(f[n_sup:, 2].sum())
        w = float(np.average(p[:n_sup, 2], weights=w_sup) - np.average(p[n_sup:, 2], weights=w_load))
        return force, w

    r = _run_quasi_static(spec, device, anchors, omega1, t_peak, 3.0 * t_peak, measure, drag_ratio, t_ramp,
                          dt_factor, samples)
    F, w = r["load"], r["disp"]
    peak = float(F.max()) if len(F) else 0.0
    ff = r["first_failure"]
    if ff is None:
        raise CalibrationError(f"three-point bending: no bond failed by t = {r['t'][-1]:.3g} s (peak load {peak:.3g} N)")
    slope = _elastic_slope(F, w, ff["load"], ff["sample"])
    to_stress = 3.0 * S / (2.0 * W * h**2)
    return dict(test="three_point_bending", mesh=mesh, placement=placement, span=S, width=W, thickness=h,
                E_flex=slope * S**3 / (48.0 * I), d11=d11, flexural_strength=to_stress * ff["load"],
                first_failure_load=ff["load"], peak_load=peak, peak_flexural_stress=to_stress * peak,
                first_failure=ff, broken=r["broken"], steps=r["steps"], dt=r["dt"],
                n_elements=r["n_elements"], n_bonds=r["n_bonds"], curve=dict(t=r["t"], load=F, deflection=w))


def uniaxial(material: BondMaterial, placement: str = "moment", mesh: str = "square", mode: str = "tension",
             length: float = 6.0, width: float = 1.0, thickness: float = 1.0, cell_size: float = 1.0,
             seed: int = 0, radius: float | None = None, density: float = 900.0, device: str = "cpu",
             omega_t_peak: float = 60.0, omega_t_ramp: float = 10.0, drag_ratio: float = 0.1, dt_factor: float = 0.5,
             samples: int = 200, end_stiffness: float = 10.0, strain_limit: float | None = None,
             bond_precision: str = kb.DEFAULT_PRECISION) -> dict:
    """Virtual uniaxial tension or compression (module docstring). end_stiffness: stiffness of
    each end line in units of the specimen's axial stiffness D11 W h / L. Returns E [Pa],
    strength [Pa] (peak |stress|), first-failure data and the curve."""
    if mode not in ("tension", "compression"):
        raise ValueError(f"mode={mode!r} must be 'tension' or 'compression'")
    spec = build_specimen(material, placement, mesh, length, width, thickness, cell_size, seed, radius, density,
                          bond_precision=bond_precision)
    L, W, h = length, width, thickness
    xs = 0.5 * cell_size
    d11 = material.d11
    k_spec = d11 * W * h / L
    mu = _ensure_mean_mass(spec) / L
    omega1 = math.pi / L * math.sqrt(d11 * W * h / mu)
    strength_est = material.sigma_t if mode == "tension" else 3.0 * max(material.sigma_t, material.cohesion)
    eps_est = strength_est / d11 if strain_limit is None else strain_limit
    t_peak = omega_t_peak / omega1
    t_ramp = omega_t_ramp / omega1
    sign = 1.0 if mode == "tension" else -1.0
    speed = eps_est * (L - 2 * xs) * (1.0 + 1.0 / end_stiffness) / (t_peak - 0.5 * t_ramp)
    k_line = end_stiffness * k_spec / W
    left = _line_anchors(spec, xs, 0.0, (k_line, k_line, k_line))
    right = _line_anchors(spec, L - xs, 0.0, (k_line, k_line, k_line), velocity=(sign * speed, 0.0, 0.0))
    nl = len(left)
    anchors = left + right
    # gauge: mean x displacement of the cells crossing x = L/4 and 3L/4
    gauges = []
    for xg in (0.25 * L, 0.75 * L):
        ch, _ = line_chords(spec.tess, xg)
        gauges.append((np.array([spec.elements.body_ids[c] for c, _, _ in ch]), np.array([ln for _, _, ln in ch])))
    x_ref = np.array([b["x"] for b in spec.builder.bodies])

    def measure(sim, ap):
        x = sim.state.x.numpy()
        u = [np.average(x[ids, 0] - x_ref[ids, 0], weights=wt) for ids, wt in gauges]
        xc = [np.average(x_ref[ids, 0], weights=wt) for ids, wt in gauges]
        strain = (u[1] - u[0]) / (xc[1] - xc[0])
        stress = float(ap.forces()[nl:, 0].sum()) / (W * h)
        return stress, strain

    r = _run_quasi_static(spec, device, anchors, omega1, t_peak, 3.0 * t_peak, measure, drag_ratio, t_ramp,
                          dt_factor, samples)
    s, e = r["load"], r["disp"]
    peak = float((sign * s).max()) if len(s) else 0.0
    ff = r["first_failure"]
    out = dict(test=f"uniaxial_{mode}", mesh=mesh, placement=placement, length=L, width=W, thickness=h, d11=d11,
               broken=r["broken"], steps=r["steps"], dt=r["dt"], n_elements=r["n_elements"], n_bonds=r["n_bonds"],
               first_failure=ff, peak_stress=peak, curve=dict(t=r["t"], stress=s, strain=e))
    if ff is None:
        out["E"] = _elastic_slope(sign * s, sign * e, peak, len(s))
        out["strength"] = None
        out["note"] = f"no bond failed up to |strain| {np.abs(e).max():.3g} ({mode})"
    else:
        out["E"] = _elastic_slope(sign * s, sign * e, sign * ff["load"], ff["sample"])
        out["strength"] = sign * ff["load"]
        out["failure_strain"] = sign * ff["disp"]
    return out


# ----------------------------------------------------------------------------- calibration


def calibrate_sigma_t(target: float, material: BondMaterial, quantity: str = "flexural_strength",
                      rtol: float = 0.01, max_iter: int = 12, keep_cohesion_ratio: bool = False, **test_kw) -> dict:
    """σ_t for which the virtual test gives ``quantity`` = target [Pa] (flexural_strength from
    three-point bending, or tensile_strength from uniaxial tension), by bisection on the test.

    The bracket starts from the linear guess σ_t ← σ_t · target / measured (exact when failure is
    by tension alone) and is widened by factors of 1.5 until it holds the target; bisection (in
    log σ_t) then stops when the measured value is within rtol of the target. keep_cohesion_ratio:
    scale the cohesion with σ_t (default: cohesion fixed). Returns a dict with sigma_t, the
    achieved value, the iterations and the last test's result."""
    if quantity == "flexural_strength":
        def run(mat):
            return three_point_bending(mat, **test_kw)["flexural_strength"]
    elif quantity == "tensile_strength":
        def run(mat):
            return uniaxial(mat, mode="tension", **test_kw)["strength"]
    else:
        raise ValueError(f"quantity={quantity!r} must be 'flexural_strength' or 'tensile_strength'")
    ratio = material.cohesion / material.sigma_t
    history = []

    def evaluate(st):
        mat = material.replace(sigma_t=st, cohesion=ratio * st if keep_cohesion_ratio else material.cohesion)
        v = run(mat)
        history.append((st, v))
        return v

    s0 = material.sigma_t
    v0 = evaluate(s0)
    if abs(v0 - target) <= rtol * target:
        return dict(sigma_t=s0, achieved=v0, target=target, quantity=quantity, iterations=history)
    s1 = s0 * target / v0
    v1 = evaluate(s1)
    if abs(v1 - target) <= rtol * target:
        return dict(sigma_t=s1, achieved=v1, target=target, quantity=quantity, iterations=history)
    lo, hi = sorted([(s0, v0), (s1, v1)], key=lambda p: p[1])
    for _ in range(max_iter):
        if lo[1] <= target <= hi[1]:
            break
        if target < lo[1]:
            s = lo[0] / 1.5
            lo, hi = (s, evaluate(s)), lo
        else:
            s = hi[0] * 1.5
            lo, hi = hi, (s, evaluate(s))
    else:
        raise CalibrationError(f"no σ_t bracket for {quantity} = {target:.4g} Pa: {history}")
    for _ in range(max_iter):
        s = math.sqrt(lo[0] * hi[0])
        v = evaluate(s)
        if abs(v - target) <= rtol * target:
            return dict(sigma_t=s, achieved=v, target=target, quantity=quantity, iterations=history)
        if v < target:
            lo = (s, v)
        else:
            hi = (s, v)
    raise CalibrationError(f"bisection did not reach rtol={rtol} in {max_iter} steps: {history}")


def calibrate(spec: dict) -> dict:
    """CLI-friendly entry: spec = {"material": {BondMaterial fields}, "test": "bending" | "tension"
    | "compression" | "sigma_t_for_flexural" | "sigma_t_for_tensile", "target": Pa (for the
    sigma_t_* tests), other keyword arguments of the test (mesh, placement, length, ...)}.
    Returns a JSON-serialisable dict (curves dropped)."""
    spec = dict(spec)
    mat = BondMaterial(**spec.pop("material"))
    test = spec.pop("test", "bending")
    target = spec.pop("target", None)
    if test == "bending":
        out = three_point_bending(mat, **spec)
    elif test in ("tension", "compression"):
        out = uniaxial(mat, mode=test, **spec)
    elif test in ("sigma_t_for_flexural", "sigma_t_for_tensile"):
        q = "flexural_strength" if test == "sigma_t_for_flexural" else "tensile_strength"
        out = calibrate_sigma_t(float(target), mat, q, **spec)
        out["iterations"] = [list(map(float, it)) for it in out["iterations"]]
    else:
        raise ValueError(f"test={test!r} unknown")
    out.pop("curve", None)
    return _jsonable(out)


def _jsonable(o):
    if isinstance(o, dict):
        return {k: _jsonable(v) for k, v in o.items() if k != "log"}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    return o


def main(argv=None) -> dict:
    """``python -m dpdem_warp.calibration '<json spec>'`` (see calibrate) -> JSON on stdout."""
    import argparse
    import json

    p = argparse.ArgumentParser(description="virtual bending / tension / compression tests of bonded ice")
    p.add_argument("spec", help='JSON, e.g. {"material": {"young": 5e9, "poisson": 0.3, "sigma_t": 1e6, '
                                '"cohesion": 2e6}, "test": "sigma_t_for_flexural", "target": 6e5, "mesh": "voronoi"}')
    a = p.parse_args(argv)
    out = calibrate(json.loads(a.spec))
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
