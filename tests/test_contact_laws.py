"""Contact law against closed-form theory (SPEC §3): Hertz impact, restitution mapping, Coulomb
friction on flat and inclined planes.

Each scene is a handful of bodies stepped a few hundred to a few thousand times, so the whole file
stays within seconds on the CPU backend. Tolerances are chosen from the measured discretisation
error (well below them) and the size of the effect a real bug would have (well above them).
"""
import math
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
from dem_scenes import (  # noqa: E402
    RADIUS,
    BlockOnPlane,
    FaceImpact,
    VertexImpact,
    VertexVertexImpact,
    contact_window,
    effective_modulus,
)

IMPACT_SPEED = 1.0  # [m/s]; δ_max ≈ 2.2 cm < r = 5 cm, so the base polyhedra never touch


# --------------------------------------------------------------------------- Hertz impact


def check_hertz_impact(scene, rec, f_on_b, f_on_a, closing):
    """Peak overlap, peak force, contact duration against Hertz theory; action = reaction; the
    undamped rebound restores the closing speed."""
    th = scene.theory
    start, end = contact_window(rec["delta"])
    # 2 % (the figure). Measured at dt = t_c/50: errors ≤ 0.03 % on δ_max, F_max and t_c.
    # A wrong effective radius (r/2 instead of r, or back) shifts δ_max by 13-15 %, the mass m
    # instead of m* = m/2 by 32 %, a missing (1 - ν²) in E* by 4 %.
    assert rec["delta"].max() == pytest.approx(th["delta_max"], rel=0.02)
    assert f_on_b.max() == pytest.approx(th["f_max"], rel=0.02)
    assert (end - start) * scene.dt == pytest.approx(th["t_c"], rel=0.02)
    # the pair kernel adds +f to one body and -f to the other: exact in float64
    np.testing.assert_allclose(f_on_a, -f_on_b, rtol=0, atol=1e-12 * th["f_max"])
    # undamped: the rebound speed equals the impact speed up to the O(dt) energy error of
    # symplectic Euler over the contact (measured 3e-5); 1e-3 catches any spurious dissipation
    assert closing[-1] == pytest.approx(scene.speed, rel=1e-3)
    # impact along the line through both COMs: no spin (rounding only; a contact point or normal
    # off that line would give a torque ~ F_max × 0.1 m and spin ~ 1e-2 rad/s)
    assert np.abs(rec["w"]).max() < 1e-9


@pytest.fixture
def vertex_impact(device):
    """Undamped vertex-on-face impact on a fixed floor at dt = t_c / 50, the coarsest step the
    spec asks for."""
    scene = VertexImpact(device, IMPACT_SPEED, restitution=1.0, steps_per_tc=50.0)
    return scene, scene.run()


def test_hertz_vertex_on_face(vertex_impact):
    scene, rec = vertex_impact
    check_hertz_impact(scene, rec, rec["f_cube"][:, 2], rec["f_floor"][:, 2], rec["v_rel"][:, 2])
    # vertical force through the COM: no lateral force or torque beyond rounding
    assert np.abs(rec["f_cube"][:, :2]).max() < 1e-9 * scene.theory["f_max"]
    assert np.abs(rec["t_cube"]).max() < 1e-9 * scene.theory["f_max"] * 1.0  # lever ~ 1 m


def test_hertz_force_law_pointwise(vertex_impact):
    """At every step the normal force equals k_n δ^1.5 (no damping), δ from the positions."""
    scene, rec = vertex_impact
    kn = 4.0 / 3.0 * effective_modulus() * math.sqrt(RADIUS)
    law = kn * np.clip(rec["delta"], 0.0, None) ** 1.5
    # float64 throughout: δ from positions of O(1 m) carries ~1e-16 m rounding, i.e. a force error
    # ≤ 1.5 (δ/δ_max)^0.5 · 1e-16 m / δ_max ≈ 1e-14 F_max; 1e-9 F_max still flags any
    # single-precision constant or intermediate (≥ 3e-8) in the law.
    err = np.abs(rec["f_cube"][:, 2] - law).max() / scene.theory["f_max"]
    assert err < 1e-9, f"max |F - k_n δ^1.5| = {err:.3g} F_max"


def test_hertz_vertex_on_face_free_floor(device):
    """The floor is free (a 1.2×1.2×0.6 m slab, m_f ≈ 0.9 m): exercises m* = m m_f / (m + m_f)."""
    scene = VertexImpact(device, IMPACT_SPEED, restitution=1.0, floor_size=(1.2, 1.2, 0.6), floor_kind="dynamic")
    assert 0.4 < scene.m_eff / scene.mass < 0.6  # m* is far from both m and m_f: the test can tell
    rec = scene.run()
    check_hertz_impact(scene, rec, rec["f_cube"][:, 2], rec["f_floor"][:, 2], rec["v_rel"][:, 2])


def test_hertz_face_on_face(device):
    """A cube landing flat is held by a manifold: four vertex-on-face sub-contacts in parallel,
    which together act as one Hertz contact of stiffness 4 k_n (theory with 4 E*)."""
    scene = FaceImpact(device, IMPACT_SPEED, restitution=1.0, steps_per_tc=50.0)
    rec = scene.run()
    # one point instead of the manifold would give δ_max 74 % larger (4^(2/5)); two points 32 %
    assert rec["n_sub"].max() == 4
    check_hertz_impact(scene, rec, rec["f_cube"][:, 2], rec["f_floor"][:, 2], rec["v_rel"][:, 2])


def test_hertz_vertex_on_vertex(device):
    """Two free cubes meeting tip to tip: two vertex sub-contacts of R* = r (see VertexVertexImpact)."""
    scene = VertexVertexImpact(device, IMPACT_SPEED, restitution=1.0, steps_per_tc=50.0)
    rec = scene.run()
    check_hertz_impact(scene, rec, rec["f_right"][:, 0], rec["f_left"][:, 0], rec["v_rel"])


# --------------------------------------------------------------------------- restitution


# 2 % (tighter than the 5 %) at dt = t_c/100 (the default dt here is t_c/164): the β(e)
# mapping is solved to 1e-10 and the O(dt) error of the explicit damping is measured at 0.7 %
# for e = 0.2 (1.2 % at t_c/50), ≤ 0.15 % for e = 0.5, 0.9; a damping force of the wrong sign or
# exponent, C_n from the wrong mass (m instead of m* ≈ m/2: e 0.5 -> 0.41) or calibration at a
# speed off by 2× (β ∝ v^(1/5)) moves e by more than 2 %.
E_TOL = 0.02
E_STEPS_PER_TC = 100.0


@pytest.mark.parametrize("e", [0.2, 0.5, 0.9])
def test_restitution_vertex_on_face(device, e):
    """Rebound / impact normal speed equals the requested e at the calibration speed."""
    scene = VertexImpact(device, IMPACT_SPEED, restitution=e, steps_per_tc=E_STEPS_PER_TC)
    rec = scene.run(duration_tc=2.0)
    contact_window(rec["delta"])  # the cube has left the floor by the end of the record
    assert rec["v_rel"][-1, 2] / IMPACT_SPEED == pytest.approx(e, rel=E_TOL)


def test_restitution_free_floor(device):
    """Same mapping with m* ≈ m/2: C_n must use the effective mass of the pair."""
    e = 0.5
    scene = VertexImpact(device, IMPACT_SPEED, restitution=e, steps_per_tc=E_STEPS_PER_TC, floor_size=(1.2, 1.2, 0.6),
                         floor_kind="dynamic")
    rec = scene.run(duration_tc=2.0)
    contact_window(rec["delta"])
    assert rec["v_rel"][-1, 2] / IMPACT_SPEED == pytest.approx(e, rel=E_TOL)


@pytest.mark.parametrize("e", [0.2, 0.5, 0.9])
def test_restitution_face_on_face(device, e):
    """A cube falling flat: its four bottom vertices meet the floor together (four sub-contacts);
    the pair must still rebound with the requested e."""
    scene = FaceImpact(device, IMPACT_SPEED, restitution=e, steps_per_tc=E_STEPS_PER_TC)
    rec = scene.run(duration_tc=2.0)
    contact_window(rec["delta"])
    assert rec["n_sub"].max() == 4
    assert rec["v_rel"][-1, 2] / IMPACT_SPEED == pytest.approx(e, rel=E_TOL)


# --------------------------------------------------------------------------- friction


G = BlockOnPlane.G
MU = 0.3


def fitted_acceleration(t, v, mask):
    """Least-squares slope of v(t) over the masked samples."""
    assert mask.sum() > 50, "too few samples in the fit window"
    return float(np.polyfit(t[mask], v[mask], 1)[0])


def test_sliding_block_decelerates_at_mu_g(device):
    v0 = 1.0
    scene = BlockOnPlane(device, theta_deg=0.0, v0=v0, friction=MU)
    t, u, v, fn = scene.run(stop=lambda u, v: v < 0.05 * v0)
    # fit away from the start (spring loading up to the Coulomb cap) and the stop (stick-slip)
    a = fitted_acceleration(t, v, (v > 0.1 * v0) & (v < 0.9 * v0))
    # 1 % (the figure). Measured 3e-5: on slip every sub-contact sits on its cap μ F_n and
    # ΣF_n = m g on average. Friction on only some sub-contacts, a cap on F_n of one contact, or a
    # velocity-dependent (viscous) tangential force would all be off by far more.
    assert a == pytest.approx(-MU * G, rel=0.01)
    # the block stays on the plane: mean normal force m g to 0.1 % over the slide
    assert fn[t > 0.02].mean() == pytest.approx(scene.mass * G, rel=1e-3)


def test_block_on_incline_below_friction_angle_sticks(device):
    theta = 12.0  # tan 12° = 0.21 < μ = 0.3 (friction angle 16.7°)
    assert math.tan(math.radians(theta)) < MU
    scene = BlockOnPlane(device, theta_deg=theta, v0=0.0, friction=MU)
    duration = 1.5
    t, u, v, fn = scene.run(duration=duration)
    du = u - u[0]
    cap = scene.slip_cap  # ≈ 1.4 mm: stretch of one tangential spring at μ F_n
    # bounded by the micro-slip scale: the sudden loading overshoots the static stretch and may
    # slip briefly (measured max |du| ≈ 2.1 cap); a block that slides would have moved
    # g (sin θ − ...) t²/2 ~ metres. 4 cap leaves room for the transient.
    assert np.abs(du).max() < 4.0 * cap
    # not growing: the tangential springs are undamped, so the block keeps oscillating about its
    # rest position; the mean position over the 3rd and 4th quarters of the run must agree to
    # 5 % of cap (measured 0.13 %): creep or slow sliding would exceed it (tangential history
    # dropped at every pair-list rebuild, tried by hand, creeps 67 cap between the two quarters).
    q3 = (t > duration / 2) & (t <= 3 * duration / 4)
    q4 = t > 3 * duration / 4
    assert abs(du[q4].mean() - du[q3].mean()) < 0.05 * cap
    # and the oscillation itself does not grow (peak to peak, 4th quarter vs 2nd quarter; 5 %
    # for the sampling of the peaks)
    q2 = (t > duration / 4) & (t <= duration / 2)
    assert np.ptp(du[q4]) <= 1.05 * np.ptp(du[q2])


def test_block_on_incline_above_friction_angle_slides(device):
    theta = 25.0  # above the friction angle atan μ = 16.7°
    scene = BlockOnPlane(device, theta_deg=theta, v0=0.0, friction=MU)
    t, u, v, fn = scene.run(duration=0.6)
    a_theory = G * (math.sin(math.radians(theta)) - MU * math.cos(math.radians(theta)))
    a = fitted_acceleration(t, v, t > 0.1)
    # 1 % (tighter than the "few %"): measured 1e-5. Friction from m g instead of the
    # normal force m g cos θ would be off by 19 %, a missing tangential-plane projection similarly.
    assert a == pytest.approx(a_theory, rel=0.01)
    assert fn[t > 0.02].mean() == pytest.approx(scene.mass * G * math.cos(math.radians(theta)), rel=1e-3)
