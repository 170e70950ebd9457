"""Bond model (SPEC §4) against closed forms: chain stiffness and wave speed, cantilever
deflection and breaking load for both bond-point placements, tension / confined-shear /
compression failure, rigid-motion invariance, post-fracture contact and energy, uniform edge
tension of a Voronoi sheet, the stable time step, the breakage log and checkpoints.

Bodies are 1 m cubes (or 1 m cells) of ice-like bonds: E = 5 GPa, ν = 0.3 (D11 = 6.73 GPa,
D22 = 1.92 GPa), σ_t = 0.6 MPa, dilation radius 2 cm; no gravity. Static answers come from
dynamic relaxation (mass-proportional drag, calibration.DragPhase), strengths from slow
quasi-static loading. Every tolerance states the measured error and what a bug would give.
"""
import math
import os
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

sys.path.insert(0, os.path.dirname(__file__))
from bond_scenes import (  # noqa: E402
    RADIUS,
    SIGMA_T,
    AnchorPhase,
    DragPhase,
    bond_material,
    build,
    kinds_for,
    omega_pair,
    report,
    rigid_transform,
    row,
    set_velocity,
    simulator,
)

from dpdem_warp.bonds import BondLogOverflow  # noqa: E402
from dpdem_warp.sheet import hex_sheet, voronoi_sheet  # noqa: E402
from dpdem_warp.timestep import TimeStepError  # noqa: E402


def tip_force_phase(s, body, force0=(0.0, 0.0, 0.0), force_rate=(0.0, 0.0, 0.0), point=None):
    spec = dict(body=body, force0=force0, force_rate=force_rate)
    if point is not None:
        spec["point"] = point
    return AnchorPhase(s.model, s.state, [spec])


# --------------------------------------------------------------------------- chain: stiffness and wave


def test_chain_axial_stiffness(device):
    """Five cubes, the first fixed, an axial force on the last: elongation = F Σ L_c/(D11 A)."""
    n = 5
    mat = bond_material()
    s = row(n, mat, kinds=kinds_for(n, fixed=[0]), device=device)
    k_link = mat.d11 * s.bonds.area / s.bonds.lc  # the model's own closed form per link
    assert k_link == pytest.approx(np.full(n - 1, mat.d11 * 1.0 / 1.0), rel=1e-12)  # A = 1 m², L_c = 1 m
    force = 1.0e5  # strain 1.5e-5, far below failure
    w0 = omega_pair(s)
    w1 = 2.0 * w0 * math.sin(math.pi / (2 * (2 * (n - 1) + 1)))  # lowest mode, fixed-free chain
    drag = DragPhase(s.model, 2.0 * w1)  # critical for the lowest mode
    sim = simulator(s, [tip_force_phase(s, n - 1, force0=(force, 0.0, 0.0)), drag])
    x0 = s.state.x.numpy()[:, 0].copy()
    steps = int(40.0 / w1 / sim.dt)  # e^-40 of the slowest mode's error
    sim.run(steps)
    u = s.state.x.numpy()[:, 0] - x0
    k_chain = force / u[-1]
    expected = 1.0 / np.sum(1.0 / k_link)
    # 1e-6 (the figure). Measured 2.1e-10 (float32 areas and 1/L_c round at 6e-8 but are
    # exact for 1 m cubes; the rest is the relaxation residual). A wrong D11 (e.g. E instead of
    # E(1-ν)/((1+ν)(1-2ν))) is off by 35%, a point area of A instead of A/m by a factor 4.
    report("chain_stiffness", rel_err=k_chain / expected - 1)
    assert k_chain == pytest.approx(expected, rel=1e-6)
    # every link carries F: the element displacements grow linearly
    np.testing.assert_allclose(np.diff(u), force / k_link, rtol=1e-6)


def _chain_modal_velocity(m, k, n_obs, force, t):
    """Exact velocity of mass n_obs of a free-free chain (masses m, springs k) under a step force
    on mass 0, by modal superposition."""
    n = len(m)
    K = np.zeros((n, n))
    for a, kk in enumerate(k):
        K[a, a] += kk
        K[a + 1, a + 1] += kk
        K[a, a + 1] -= kk
        K[a + 1, a] -= kk
    Mh = 1.0 / np.sqrt(m)
    w2, phi = np.linalg.eigh(Mh[:, None] * K * Mh[None, :])
    phi = Mh[:, None] * phi  # mass-normalised modes
    f = np.zeros(n)
    f[0] = force
    g = phi.T @ f
    w = np.sqrt(np.maximum(w2, 0.0))
    v = np.zeros_like(t)
    for j in range(n):
        if w[j] < 1e-9 * w.max():
            v += phi[n_obs, j] * g[j] * t  # rigid mode
        else:
            v += phi[n_obs, j] * g[j] * np.sin(w[j] * t) / w[j]
    return v


def _half_rise_time(t, v, level):
    i = int(np.argmax(v >= level))
    assert i > 0, "the front did not arrive"
    return float(t[i - 1] + (level - v[i - 1]) / (v[i] - v[i - 1]) * (t[i] - t[i - 1]))


def test_chain_longitudinal_wave(device):
    """A step force on the end of a free 41-cube chain: the front reaches cube 30 when the
    model's own mass-spring chain says, and near 30 L / c with c = L sqrt(k/m)."""
    n, obs = 41, 30
    mat = bond_material(damping_ratio=0.0)
    s = row(n, mat, device=device)
    w0 = omega_pair(s)
    sim = simulator(s, [tip_force_phase(s, 0, force0=(1.0e5, 0.0, 0.0))], dt=0.02 / w0, use_graph=False)
    steps = int(36.0 / w0 / sim.dt)
    t = np.zeros(steps + 1)
    v = np.zeros(steps + 1)
    for k in range(steps):
        sim.step()
        # symplectic Euler: the velocity after step k is the one of the half step (k + 1/2) dt
        t[k + 1] = (k + 0.5) * sim.dt
        v[k + 1] = s.state.v.numpy()[obs, 0]
    sim.check()
    m = np.asarray(s.model.mass)
    k_link = mat.d11 * s.bonds.area / s.bonds.lc
    z = 1.0e5 / math.sqrt(k_link[0] * m[0])  # particle speed behind the front: F / sqrt(k m)
    t_sim = _half_rise_time(t, v, 0.5 * z)
    t_model = _half_rise_time(t, _chain_modal_velocity(m, k_link, obs, 1.0e5, t), 0.5 * z)
    # 1% against the exact solution of the model's chain. Measured -0.03% (the O((ω dt)²) phase
    # error of symplectic Euler). A stiffness off by 10% moves the front by 5%; a lumped mass
    # that counted the rounded-off edges (≈0.5%) shifts it by 0.25%, below this tolerance.
    report("chain_wave", rel_err_model=t_sim / t_model - 1, rel_err_continuum=t_sim / (obs / w0) - 1)
    assert t_sim == pytest.approx(t_model, rel=0.01)
    # 5% against the continuum arrival 30 L / c: the discrete front is dispersed over ~n^(1/3)
    # cubes and its half rise lags (measured +3.7%)
    assert t_sim == pytest.approx(obs / w0, rel=0.05)


# --------------------------------------------------------------------------- cantilever


def _cantilever_deflection(device, placement, n=11, force=1.0e3):
    mat = bond_material(cohesion=10 * SIGMA_T)
    s = row(n, mat, placement, kinds=kinds_for(n, fixed=[0]), device=device)
    K = n - 1
    I = 1.0 / 12.0
    mu = float(s.model.mass[1])  # per metre
    stiff = 3.0 if placement == "corners" else 1.0
    w1 = 3.516 * math.sqrt(stiff * mat.d11 * I / mu) / K**2
    drag = DragPhase(s.model, 2.0 * w1)
    sim = simulator(s, [tip_force_phase(s, n - 1, force0=(0.0, 0.0, -force)), drag])
    z0 = s.state.x.numpy()[:, 2].copy()
    sim.run(int(25.0 / w1 / sim.dt))
    dz = s.state.x.numpy()[:, 2] - z0
    return -dz[-1], mat, K


@pytest.fixture(scope="module")
def cantilever_cpu():
    return {p: _cantilever_deflection("cpu", p) for p in ("moment", "corners")}


def test_cantilever_deflection(device, request):
    """Ten free cubes cantilevered from a fixed one, tip load F at the last cube's centre.

    Euler–Bernoulli with the stiffness the model implies: E_eff = D11 (the normal springs), I =
    b h³/12, L = K L_e = distance from the clamped cube's centre to the loaded one's (each face's
    springs span L_c = one centre-to-centre distance): δ = F L³ / (3 D11 I)."""
    # the CPU results are shared with other tests (module fixture); asked for only on CPU, so a CUDA
    # machine without a CPU compiler runs the CUDA case alone
    res = (request.getfixturevalue("cantilever_cpu") if device == "cpu"
           else {p: _cantilever_deflection(device, p) for p in ("moment", "corners")})
    (d_m, mat, K), (d_c, _, _) = res["moment"], res["corners"]
    F, Le, I, A = 1.0e3, 1.0, 1.0 / 12.0, 1.0
    eb = F * (K * Le) ** 3 / (3.0 * mat.d11 * I)
    # 5% (the figure). Measured +0.62%: the shear springs add K F L_c / (D22 A) (+0.88%)
    # and the faces lump the curvature (-1/(4K²) = -0.25%). corners-stiffness here would be -66%.
    bend_m = F * Le**3 * (K**3 / 3.0 - K / 12.0) / (mat.d11 * I)
    shear = F * K * Le / (mat.d22 * A)
    report("cantilever_deflection", rel_err_eb=d_m / eb - 1, rel_err_timoshenko=d_m / (bend_m + shear) - 1,
           rel_err_corners=d_c / (bend_m / 3 + shear) - 1, bending_ratio=(d_m - shear) / (d_c - shear))
    assert d_m == pytest.approx(eb, rel=0.05)
    # tighter: the model's own discrete Timoshenko beam (rotational springs D11 I / L_c at the
    # faces, shear springs D22 A / L_c): Σ_f (distance to load)² L_c / (D11 I) + K L_c / (D22 A)
    assert d_m == pytest.approx(bend_m + shear, rel=2e-3)  # measured -1.1e-6 (relaxation residual)
    # corners: the points give the face 3 I (A h²/4), so bending is 3× stiffer; the shear part is
    # unchanged. Pinned to 1%: measured ratio of the bending parts 3.000002.
    assert d_c == pytest.approx(bend_m / 3.0 + shear, rel=0.01)
    assert (d_m - shear) / (d_c - shear) == pytest.approx(3.0, rel=0.01)


def _cantilever_break(device, placement, damping_ratio=0.1, n=4):
    """Tip force ramp on a 3-cube cantilever; returns the tip force at the first failure and the
    first failure's bond and mode."""
    mat = bond_material(cohesion=5 * SIGMA_T, damping_ratio=damping_ratio)
    s = row(n, mat, placement, kinds=kinds_for(n, fixed=[0]), device=device)
    K = n - 1
    a = K - 0.5  # lever arm from the root face (x = 1) to the load (centre of the last cube)
    stiff = 3.0 if placement == "corners" else 1.0
    f_beam = SIGMA_T * (1.0 * 1.0**2 / 6.0) / a * stiff  # beam theory: σ = 6 M / (b h²)
    mu = float(s.model.mass[1])
    w1 = 3.516 * math.sqrt(stiff * mat.d11 / 12.0 / mu) / K**2
    t_break = 60.0 / w1
    rate = f_beam / t_break
    drag = DragPhase(s.model, 0.1 * w1)  # 5% of critical on the first mode: damps the start-up
    sim = simulator(s, [tip_force_phase(s, n - 1, force_rate=(0.0, 0.0, -rate)), drag], block_steps=20)
    sim.run(int(1.5 * t_break / sim.dt), callback=s.phase.drain, every=20)
    s.phase.drain()
    lg = s.phase.log
    assert len(lg["step"]), "the cantilever did not break"
    f_break = rate * lg["time"][0]  # force control: the load at the failing step is exact
    return f_break, f_beam / stiff, lg, s


@pytest.fixture(scope="module")
def cantilever_break_cpu():
    return {p: _cantilever_break("cpu", p) for p in ("moment", "corners")}


def test_cantilever_breaking_load(device, request):
    """Beam theory: the root face breaks when σ_t = 6 M/(b h²), M = F a (a = 2.5 m)."""
    res = (request.getfixturevalue("cantilever_break_cpu") if device == "cpu"
           else {p: _cantilever_break(device, p) for p in ("moment", "corners")})
    f_m, f_theory, lg, _ = res["moment"]
    # 10% (the figure). Measured +0.3% (the drag and inertia of the slow ramp); the
    # corner-extrapolated stress is exact for the linear field the 2×2 Gauss points carry.
    report("cantilever_break", rel_err_moment=f_m / f_theory - 1, corners_ratio=res["corners"][0] / f_theory)
    assert f_m == pytest.approx(f_theory, rel=0.10)
    assert f_m == pytest.approx(f_theory, rel=0.01)
    # the root face, in tension, its two top points (z > 0: a downward tip load hogs) first
    assert set(lg["bond"][lg["step"] == lg["step"][0]]) == {0}
    assert (lg["mode"][lg["step"] == lg["step"][0]] == 1).all()
    assert (lg["z"][lg["step"] == lg["step"][0]] > 0).all()
    # corners: the corner points carry 1/3 of the extreme-fibre stress, so the beam breaks at 3×
    # the beam-theory load (SPEC §4); pinned at 3 ± 3% (measured 3.016)
    f_c = res["corners"][0]
    assert f_c / f_theory == pytest.approx(3.0, rel=0.03)


def test_damping_effect(cantilever_break_cpu):
    """Bond damping: ζ is the damping ratio of the pair's axial mode (free decay of one cube on a
    fixed one), and its effect on the cantilever breaking load is below 0.5% (measured)."""
    mat = bond_material(damping_ratio=0.1)
    s = row(2, mat, kinds=kinds_for(2, fixed=[0]))
    sim = simulator(s, dt=0.01 / omega_pair(s), use_graph=False)
    set_velocity(s.state, 1, (1e-3, 0.0, 0.0))
    x = []
    for _ in range(int(12 * 2 * math.pi / (omega_pair(s) * sim.dt))):
        sim.step()
        x.append(s.state.x.numpy()[1, 0])
    x = np.array(x) - np.mean(x[-50:])
    peaks = [x[i] for i in range(1, len(x) - 1) if x[i] > x[i - 1] and x[i] >= x[i + 1] and x[i] > 0]
    delta = math.log(peaks[0] / peaks[1])  # logarithmic decrement
    zeta = delta / math.sqrt(4 * math.pi**2 + delta**2)
    # 3%: measured ζ = 0.100001 (fixed partner: m* = m, the pair's axial mode); a damping that used
    # the sum of the masses or per-point stiffness without the area share would be off by ≥ 40%
    assert zeta == pytest.approx(0.1, rel=0.03)
    f0 = _cantilever_break("cpu", "moment", damping_ratio=0.0)[0]
    f1 = cantilever_break_cpu["moment"][0]
    report("damping", zeta=zeta, break_load_change=f1 / f0 - 1)
    # the effect on a quasi-static strength: measured +0.04%; 0.5% bound
    assert f1 == pytest.approx(f0, rel=5e-3)


# --------------------------------------------------------------------------- failure


def test_tension_bar_breaks_at_sigma_t(device):
    """Four cubes, the first fixed, the last pulled at constant speed (kinematic): the reaction
    at the fixed end peaks at σ_t A, and the break is logged as tension at σ_t."""
    n = 4
    mat = bond_material(cohesion=5 * SIGMA_T)
    s = row(n, mat, kinds=kinds_for(n, fixed=[0], kinematic=[n - 1]), device=device)
    w0 = omega_pair(s)
    elong = 3 * SIGMA_T / mat.d11  # three links at σ_t
    t_fail = 300.0 / w0  # ~100 transit times of the bar
    set_velocity(s.state, n - 1, (elong / t_fail, 0.0, 0.0))
    sim = simulator(s, use_graph=False)
    peak, f_at_break, steps = 0.0, None, int(1.3 * t_fail / sim.dt)
    for _ in range(steps):
        sim.step()
        fx = s.state.f.numpy()[0, 0]  # bond force on the fixed cube (+x: pulled toward the bar)
        peak = max(peak, fx)
        if s.phase.broken_counts()["points"] and f_at_break is None:
            f_at_break = peak
    s.phase.drain()
    lg = s.phase.log
    # 2% (the figure). Measured +0.07%: the bond damping of the slow pull (ζ = 0.1)
    # and the start-up wave. A strength check on the extrapolated instead of the uniform stress
    # would not matter here; σ_t on the wrong sign (compression) would never break.
    report("tension_bar", rel_err=peak / SIGMA_T - 1)
    assert peak == pytest.approx(SIGMA_T * 1.0, rel=0.02)
    # the three links carry the same force, so they reach σ_t in the same step (to rounding):
    # whole faces fail, every point in tension, each at σ_t to within one step's increment
    assert (lg["mode"] == 1).all() and len(lg["mode"]) % 4 == 0 and len(lg["mode"]) >= 4
    assert lg["sigma"] == pytest.approx(np.full(len(lg["sigma"]), SIGMA_T), rel=1e-3)
    assert s.phase.broken_counts()["bonds"] == len(lg["mode"]) // 4


@pytest.mark.parametrize("placement", ["moment", "corners"])
def test_confined_shear_mohr_coulomb(device, placement):
    """Two cubes, the first fixed: a compressive force σ_c A and a slowly increasing shear load
    (a spring to a target moving along y), both through the face centroid so that the face
    stress is uniform. The face fails in shear at τ = c + σ_c tan φ; afterwards contact carries
    the compression."""
    mat = bond_material(cohesion=0.3e6, friction_angle_deg=35.0)
    s = row(2, mat, placement, kinds=["fixed", "dynamic"], device=device)
    sigma_c, area = 2.0e6, 1.0
    tau_f = mat.cohesion + sigma_c * mat.tan_phi
    k_t = mat.d22 * area / 1.0
    w0 = omega_pair(s)
    t_fail = 400.0 / w0
    face = (1.0, 0.5, 0.0)  # centroid of the shared face
    slide = tau_f * area / k_t * 2.0  # target travel at failure (spring as stiff as the bond)
    loads = AnchorPhase(s.model, s.state, [
        dict(body=1, point=face, force0=(-sigma_c * area, 0.0, 0.0)),
        dict(body=1, point=face, stiffness=(0.0, k_t, k_t), velocity=(0.0, slide / t_fail, 0.0)),
    ], ramp_time=0.1 * t_fail)
    # no rebuild on the interval, and a sub-contact list margin (1 m) that no motion here uses up:
    # only the bond kernel's hand-over can give the pair to contact (the slot and a new list)
    sim = simulator(s, [loads, DragPhase(s.model, 0.2 * w0)], block_steps=2, rebuild_interval=10**9,
                    list_margin=1.0)
    rec = []
    while s.phase.broken_counts()["bonds"] == 0 and sim.time < 2 * t_fail:
        sim.run(2)
        rec.append((sim.steps_done, s.state.f.numpy()[0].copy()))  # bond force on the fixed cube
    s.phase.drain()
    lg = s.phase.log
    assert len(lg["step"]) == 4 and (lg["mode"] == 2).all(), "expected a shear failure of all four points"
    # the last sample before the first failure (the P-Δ moment of the sliding cube makes the
    # normal stress 0.6% non-uniform, so one pair of points goes a few steps before the other)
    f_before = [f for n, f in rec if n <= lg["step"][0]][-1]
    tau_meas, sig_meas = f_before[1] / area, -f_before[0] / area
    assert sig_meas == pytest.approx(sigma_c, rel=1e-3)  # the confinement is there
    # 2% (the figure); measured -0.3% (moment) / -0.1% (corners): the sample spacing of
    # two steps and the non-uniformity.
    # Tension positive: a criterion that used σ instead of max(−σ, 0) would fail at τ = c, 20%
    # of the load here; the strength at the point must include the σ_c tan φ term.
    report(f"confined_shear_{placement}", rel_err=tau_meas / (mat.cohesion + sig_meas * mat.tan_phi) - 1)
    assert tau_meas == pytest.approx(mat.cohesion + sig_meas * mat.tan_phi, rel=0.02)
    first = lg["step"] == lg["step"][0]  # the later points fail overloaded by the redistribution
    assert lg["tau"][first] == pytest.approx(np.full(first.sum(), tau_f), rel=0.01)
    # contact takes over: the compression is still applied, the bond has no intact point, and
    # the fixed cube now feels it through contact (elastic Hertz overlap, settled by the drag)
    sim.run(int(40.0 / w0 / sim.dt) // 2 * 2)
    assert s.phase.intact()[0] == 0
    assert -s.state.f.numpy()[0, 0] == pytest.approx(sigma_c * area, rel=0.05)


@pytest.mark.parametrize("placement", ["moment", "corners"])
def test_pure_compression_does_not_fail(device, placement):
    """A bond compressed to 20 σ_t (and back) never fails: neither in tension nor in shear."""
    mat = bond_material()
    s = row(2, mat, placement, kinds=["fixed", "kinematic"], device=device)
    sim = simulator(s, dt=1e-4, use_graph=False)
    dn = 20 * SIGMA_T / mat.d11
    set_velocity(s.state, 1, (-dn / (100 * sim.dt), 0.0, 0.0))
    sim.run(100)
    pr = s.phase.probe(s.state)
    assert pr["sigma"] == pytest.approx(np.full(4, -20 * SIGMA_T), rel=1e-6)
    set_velocity(s.state, 1, (dn / (100 * sim.dt), 0.0, 0.0))
    sim.run(100)
    assert s.phase.broken_counts()["points"] == 0
    assert s.phase.intact()[0] == 4


# --------------------------------------------------------------------------- frames and rigid motion


def test_rigid_motion_gives_no_bond_force(device):
    """A whole bonded Voronoi sheet moved rigidly (rotation 0.9 rad about a skew axis + 100 m
    shift) and given a rigid velocity field: zero strain, zero force, the normals turn with it."""
    tess = voronoi_sheet(4.0, 3.0, 0.5, 1.0, seed=3)
    s = build(tess, bond_material(), device=device)
    n0 = s.phase.probe(s.state)["normal"]
    rot = Rotation.from_rotvec(0.9 * np.array([1.0, 2.0, 3.0]) / math.sqrt(14.0))
    rigid_transform(s.state, rot, shift=(100.0, -50.0, 20.0), omega=(0.3, -0.2, 0.5), velocity=(1.0, 2.0, -1.0))
    pr = s.phase.probe(s.state)
    # strain < 1e-9 (the figure): measured 1.1e-14 (float64 poses, relative transform per
    # bond). A normal taken from one body only, or p_j from the wrong frame, gives strains of
    # order the rotation angle (0.9) here.
    report("rigid_motion", max_strain=np.abs(pr["strain"]).max(),
           max_force_rel=np.abs(pr["force"]).max() / (s.bonds.material.d11 * s.bonds.point_area.max()))
    assert np.abs(pr["strain"]).max() < 1e-9
    scale = s.bonds.material.d11 * s.bonds.point_area.max()  # force of a unit strain on one point
    # the velocity field is rigid: bond damping (ζ = 0.1) must see zero relative velocity too
    assert np.abs(pr["force"]).max() < 1e-9 * scale
    np.testing.assert_allclose(pr["normal"], rot.apply(n0), atol=1e-12)
    # bisector: turn body j of bond 0 relative to i by 0.2 rad about an axis in the face plane;
    # the bond normal must turn by 0.1 rad (the angle bisecting the two faces)
    s2 = build(tess, bond_material(), device=device)
    i, j = int(s2.bonds.i[0]), int(s2.bonds.j[0])
    n = s2.bonds.normal[0]
    axis = np.cross(n, [0.0, 0.0, 1.0])
    axis /= np.linalg.norm(axis)
    q = s2.state.q.numpy()
    q[j] = (Rotation.from_rotvec(0.2 * axis) * Rotation.from_quat(q[j])).as_quat()
    s2.state.q.assign(q)
    nb = s2.phase.probe(s2.state)["normal"][0]
    # 1e-6: the face normal is stored in float32 (a 1e-7 rad direction error mixes normal and
    # shear strain at 1e-7 relative; it cannot create strain at rest). Measured 7e-9.
    np.testing.assert_allclose(nb, Rotation.from_rotvec(0.1 * axis).apply(n), atol=1e-6)
    assert i != j


@pytest.mark.parametrize("placement", ["moment", "corners"])
def test_mixed_precision_matches_float64(device, placement):
    """precision='mixed' (float32 per-point work after the bond's relative transform was formed
    in float64), both placements: a rigid move 100 m away still gives zero strain, and a deformed
    sheet there gives float64's strains, failure stresses and body forces to float32 rounding."""
    tess = voronoi_sheet(4.0, 3.0, 0.5, 1.0, seed=3)
    s64 = build(tess, bond_material(), placement, device=device, precision="float64")
    s32 = build(tess, bond_material(), placement, device=device, precision="mixed")
    rot = Rotation.from_rotvec(0.9 * np.array([1.0, 2.0, 3.0]) / math.sqrt(14.0))
    for s in (s64, s32):
        rigid_transform(s.state, rot, shift=(100.0, -50.0, 20.0), omega=(0.3, -0.2, 0.5), velocity=(1.0, 2.0, -1.0))
    pr = s32.phase.probe(s32.state)
    scale = s32.bonds.material.d11 * s32.bonds.point_area.max()  # force of a unit strain on one point
    # 1e-9 (the figure), as for float64: the float32 work multiplies the small relative
    # quantities, so it adds relative, not absolute, error. Measured 1.1e-14 (strain) and 8.5e-15
    # (force), as for float64.
    assert np.abs(pr["strain"]).max() < 1e-9
    assert np.abs(pr["force"]).max() < 1e-9 * scale
    # deform both alike: body moves of 1e-4 m and turns of 1e-4 rad, strains up to ~2e-4 (above
    # the failure strain 1.2e-4: the probe does not break bonds)
    rng = np.random.default_rng(5)
    dx = rng.normal(0.0, 1e-4, (s64.model.n_bodies, 3))
    turn = Rotation.from_rotvec(rng.normal(0.0, 1e-4, (s64.model.n_bodies, 3)))
    for s in (s64, s32):
        s.state.x.assign(s.state.x.numpy() + dx)
        s.state.q.assign((turn * Rotation.from_quat(s.state.q.numpy())).as_quat())
    a, b = s64.phase.probe(s64.state), s32.phase.probe(s32.state)
    # of the largest value: 1e-6 for strains and forces (float32 rounds at 6e-8; measured 5e-8 to
    # 2.3e-7 over four seeds), 3e-6 for the failure stresses (the corner field differences
    # area-weighted sums: measured 2e-7 to 1.0e-6); forming δ in float32 instead would err by
    # 1e-5 in strain here (the 100 m shift), ~5 % of the largest
    for k, tol in (("strain", 1e-6), ("sigma_f", 3e-6), ("tau_f", 3e-6), ("body_force", 1e-6),
                   ("body_torque", 1e-6)):
        err = np.abs(a[k] - b[k]).max() / np.abs(a[k]).max()
        report(f"mixed_precision_{placement}", **{f"{k}_rel_err": err})
        assert err < tol, f"{k}: mixed differs from float64 by {err:.1e} of the largest value"
    assert np.abs(a["strain"]).max() > 5e-5  # the sheet is really strained
    assert np.abs(a["strain"] - b["strain"]).max() > 0  # and the mixed kernel ran (it rounds in float32)


# --------------------------------------------------------------------------- fracture + contact


def test_fragments_interact_by_contact(device):
    """Two halves of a bonded hex sheet driven into each other at ±1 m/s, weak bonds: the sheet
    fractures, fragments collide through contact. Closed conservative system (no gravity, no bond
    damping, elastic frictionless contacts), so at every sample
        E(t) = kinetic + bond elastic + contact elastic  must equal  E(0) − released(t),
    released = the elastic energy of the points that failed (logged). No NaN; contact overlaps
    stay inside the dilation radius (the base polyhedra never meet)."""
    tess = hex_sheet(4.0, 2.0, 0.5, 1.0)
    mat = bond_material(sigma_t=0.3e6, cohesion=0.3e6, friction_angle_deg=20.0, damping_ratio=0.0)
    s = build(tess, mat, device=device, restitution=1.0, friction=0.0)
    x = s.state.x.numpy()
    v = np.zeros_like(x)
    v[:, 0] = np.where(x[:, 0] < 2.0, 1.0, -1.0)
    s.state.v.assign(v)
    sim = simulator(s, dt_factor=0.05, block_steps=20)
    sim.collision.enable_diagnostics()
    m = np.asarray(s.model.mass)
    inertia = s.model.inertia_host

    def energy():
        st = s.state.numpy()
        wb = Rotation.from_quat(st["q"]).apply(st["w"], inverse=True)
        ke = 0.5 * (m * (st["v"] ** 2).sum(1)).sum() + 0.5 * (inertia * wb**2).sum()
        eb = s.phase.elastic_energy(s.state)
        ec = float(sim.collision.diag.energy.numpy().sum())
        return ke, eb, ec

    e0 = sum(energy())
    released, worst, rows, max_depth = 0.0, 0.0, [], 0.0
    for _ in range(150):
        sim.run(20)
        new = s.phase.drain()
        released += float(new["energy"].sum())
        ke, eb, ec = energy()
        rows.append((ke, eb, ec, released))
        worst = max(worst, abs(ke + eb + ec + released - e0) / e0)
        max_depth = max(max_depth, float(sim.collision.diag.depth.numpy().max()))
    n_broken = s.phase.broken_counts()
    assert n_broken["bonds"] >= 3, "the sheet should fracture"
    assert max(r[2] for r in rows) > 1e-6 * e0, "fragments should touch through contact"
    # energy: 2% of E(0). Measured 0.25% with 22% of E(0) released by 27 broken bonds (the O(ω dt) energy oscillation of symplectic Euler at
    # dt = 0.05 dt_stable, and the bond force's second-order non-conservative part). A broken
    # point whose energy was not released, or a contact starting with the bond's full overlap
    # as a Hertz spring that stores more than the bond did, would break this by far more.
    report("fracture_energy", worst_rel=worst, released_rel=released / e0, max_depth=max_depth,
           broken_bonds=n_broken["bonds"], max_contact_energy_rel=max(r[2] for r in rows) / e0)
    assert worst < 0.02
    # contact overlaps: inside the dilation radius (2 cm; r_A + r_B = 4 cm); measured 0.5 mm
    assert max_depth < RADIUS
    assert np.isfinite(s.state.x.numpy()).all()


# --------------------------------------------------------------------------- Voronoi sheet, uniform tension


def test_voronoi_sheet_uniform_tension(device):
    """A Voronoi sheet (6 × 4 m, 1 m cells) under a uniform traction σ0 on its x = 0 and x = 6 m
    edges (each boundary cell loaded at its edge's centre ∝ edge length), relaxed to static.
    Mean stress (Love–Weber average of the bond point forces and the edge loads over the sheet
    volume) and the stress transmitted across the cut x = 3 m both equal σ0."""
    L, W, h, sigma0 = 6.0, 4.0, 0.5, 1.0e5
    tess = voronoi_sheet(L, W, h, 1.0, seed=7)
    mat = bond_material(sigma_t=5e6, cohesion=5e6)
    s = build(tess, mat, device=device)
    zmid = tess.z_bottom + 0.5 * h
    specs = []
    for c, poly in enumerate(tess.cells):
        for a, b in zip(poly, np.roll(poly, -1, axis=0)):
            for xe, sgn in ((0.0, -1.0), (L, 1.0)):
                if abs(a[0] - xe) < 1e-9 and abs(b[0] - xe) < 1e-9:
                    ln = abs(b[1] - a[1])
                    specs.append(dict(body=int(s.els.body_ids[c]), point=(xe, 0.5 * (a[1] + b[1]), zmid),
                                      force0=(sgn * sigma0 * ln * h, 0.0, 0.0)))
    loads = AnchorPhase(s.model, s.state, specs)
    w1 = math.pi * math.sqrt(mat.d11 / 900.0) / L
    sim = simulator(s, [loads, DragPhase(s.model, 2.0 * w1)])
    sim.run(int(30.0 / w1 / sim.dt))
    pr = s.phase.probe(s.state)
    x = s.state.x.numpy()
    pi = s.bonds.point_bond
    bi, bj = s.bonds.i[pi], s.bonds.j[pi]
    f = pr["force"]  # on body i at p_i; -f on body j at p_j
    p_i = pr["pos"]
    # p_j = p_i + d: recover d from the strains is not needed: |d| ~ 1e-5 m changes the sum by 1e-5
    love = np.einsum("ka,kb->ab", p_i - x[bi], f) + np.einsum("ka,kb->ab", p_i - x[bj], -f)
    ext = loads.points(s.state) - x[loads.body]
    love += np.einsum("ka,kb->ab", ext, loads.forces())
    sigma_mean = love / (L * W * h)
    # 2% (the figure); measured 1.4e-5. An error in the torque of the bond on body j, in
    # the area shares or in the force direction breaks the static equilibrium this relies on.
    report("voronoi_tension", rel_err=sigma_mean[0, 0] / sigma0 - 1, yy=sigma_mean[1, 1] / sigma0,
           xy=sigma_mean[0, 1] / sigma0)
    assert sigma_mean[0, 0] == pytest.approx(sigma0, rel=0.02)
    assert abs(sigma_mean[1, 1]) < 0.02 * sigma0 and abs(sigma_mean[0, 1]) < 0.02 * sigma0
    # cut at x = L/2: the bonds between bodies on the two sides carry the whole load
    left = x[:, 0] < L / 2
    cross = left[bi] != left[bj]
    fx = np.where(left[bi[cross]], -f[cross, 0], f[cross, 0])  # force on the left part
    assert -fx.sum() / (W * h) == pytest.approx(sigma0, rel=0.02)  # measured 1e-5


# --------------------------------------------------------------------------- time step


def _stiffness_eigen(s, eps=1e-7):
    """Highest frequency of the linearised bond network (free bodies), by probing the kernel."""
    st = s.state
    x0, q0 = st.x.numpy().copy(), st.q.numpy().copy()
    n = len(x0)
    Kmat = np.zeros((6 * n, 6 * n))
    for b in range(n):
        for d in range(6):
            cols = []
            for sgn in (1.0, -1.0):
                x, q = x0.copy(), q0.copy()
                e = np.zeros(3)
                e[d % 3] = sgn * eps
                if d < 3:
                    x[b] += e
                else:
                    q[b] = (Rotation.from_rotvec(e) * Rotation.from_quat(q[b])).as_quat()
                st.x.assign(x)
                st.q.assign(q)
                pr = s.phase.probe(st)
                cols.append(np.concatenate([pr["body_force"], pr["body_torque"]], axis=1).reshape(-1))
            Kmat[:, 6 * b + d] = -(cols[0] - cols[1]) / (2 * eps)
    st.x.assign(x0)
    st.q.assign(q0)
    # rows and columns are both body-major: (f_x, f_y, f_z, t_x, t_y, t_z) of body 0, then body 1, ...
    F = Kmat
    R = Rotation.from_quat(q0).as_matrix()
    Mass = np.zeros((6 * n, 6 * n))
    for b in range(n):
        Mass[6 * b:6 * b + 3, 6 * b:6 * b + 3] = s.model.mass[b] * np.eye(3)
        Mass[6 * b + 3:6 * b + 6, 6 * b + 3:6 * b + 6] = R[b] @ np.diag(s.model.inertia_host[b]) @ R[b].T
    Ks = 0.5 * (F + F.T)
    Li = np.linalg.inv(np.linalg.cholesky(Mass))
    w2 = np.linalg.eigvalsh(Li @ Ks @ Li.T)
    return math.sqrt(w2.max())


def test_stable_time_step_includes_bonds(device):
    """The bond phase's limit bounds the true highest frequency (eigenvalues of the stiffness
    probed from the kernel) without being absurdly conservative, feeds the Simulator's dt_stable,
    and a dt above it is refused."""
    tess = hex_sheet(3.0, 2.0, 0.5, 1.0)
    mat = bond_material(damping_ratio=0.0)
    s = build(tess, mat, device=device)
    w_true = _stiffness_eigen(s)
    limit = s.phase.time_step_limit()
    # ω_bound ≥ ω_true: the block-Gershgorin bound is an upper bound; measured ratio 2.59 (2.16
    # for a row of three cubes): the rotational lever arms |r|²/I_min and the sum over faces of
    # different directions make it conservative, so dt_stable is ~2.6× below the true 1/ω_max
    report("time_step", bound_over_true=1.0 / limit / w_true)
    assert 1.0 / limit >= w_true
    assert 1.0 / limit <= 3.5 * w_true
    sim = simulator(s, dt_factor=1.0)
    assert sim.dt_stable <= limit * (1 + 1e-12)
    with pytest.raises(TimeStepError):
        simulator(s, dt=1.01 * sim.dt_stable)
    # damping shortens it: (sqrt(1 + 4ζ²) − 2ζ) / ω
    s2 = build(tess, bond_material(damping_ratio=0.5), device=device)
    assert s2.phase.time_step_limit() == pytest.approx(limit * (math.sqrt(2.0) - 1.0), rel=1e-12)
    # stable at the limit: 2000 steps of an undamped sheet with random velocities stay bounded
    rng = np.random.default_rng(0)
    s.state.v.assign(rng.normal(0, 1e-3, (s.model.n_bodies, 3)))
    sim.run(2000)
    assert np.abs(s.state.v.numpy()).max() < 1e-2


# --------------------------------------------------------------------------- log, counts, checkpoints


def test_breakage_log_overflow_raises(device):
    """Eight points fail in one block but the log holds two: the run itself stops after the block
    (Simulator.check asks every phase), and check / drain raise naming log_capacity."""
    n = 3
    mat = bond_material(cohesion=5 * SIGMA_T)
    s = row(n, mat, kinds=kinds_for(n, fixed=[0], kinematic=[n - 1]), device=device, log_capacity=2)
    set_velocity(s.state, n - 1, (1.0, 0.0, 0.0))  # fast: both faces tear within the block
    sim = simulator(s, block_steps=50)
    with pytest.raises(BondLogOverflow, match="log_capacity=2"):
        sim.run(50)
    with pytest.raises(BondLogOverflow, match="log_capacity=2"):
        s.phase.check()
    with pytest.raises(BondLogOverflow, match="log_capacity=2"):
        s.phase.drain()


def test_log_counts_and_checkpoint(device, tmp_path):
    """Broken counts, per-step counts and the CSV log agree; a restart from a checkpoint taken
    mid-fracture continues bit-identically (bond masks, counters and the device log included)."""
    n = 4
    mat = bond_material(cohesion=5 * SIGMA_T)

    def scene():
        s = row(n, mat, kinds=kinds_for(n, fixed=[0], kinematic=[n - 1]), device=device)
        set_velocity(s.state, n - 1, (0.05, 0.0, 0.0))
        return s, simulator(s, block_steps=10)

    s, sim = scene()
    t_fail = 3 * SIGMA_T / mat.d11 / 0.05
    sim.run(int(0.9 * t_fail / sim.dt) // 10 * 10)
    ck = {k: a.numpy().copy() for k, a in sim.checkpoint_arrays().items()}
    sc = sim.checkpoint_scalars()
    sim.run(400)
    s.phase.drain()
    ref_x = s.state.x.numpy()
    ref_log = s.phase.log
    counts = s.phase.broken_counts()
    assert counts["points"] == len(ref_log["step"]) > 0
    steps, per = s.phase.broken_per_step()
    assert per.sum() == counts["points"]
    s.phase.write_log(tmp_path / "log.csv")
    lines = (tmp_path / "log.csv").read_text().splitlines()
    assert len(lines) == counts["points"] + 1 and "tension" in lines[1]

    s2, sim2 = scene()
    assert any(k.startswith("phase0/bonds/") for k in sim2.checkpoint_arrays())
    sim2.restore(ck, sc)
    sim2.run(400)
    s2.phase.drain()
    np.testing.assert_array_equal(s2.state.x.numpy(), ref_x)
    for k in ("step", "bond", "point", "sigma"):
        np.testing.assert_array_equal(s2.phase.log[k], ref_log[k])
