"""Virtual material tests (dpdem_warp.calibration) on small square-cell beams: the macroscopic
properties the bond parameters produce, and the σ_t bisection for a target flexural strength."""
import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(__file__))
from bond_scenes import bond_material, report  # noqa: E402

from dpdem_warp.calibration import calibrate, calibrate_sigma_t, three_point_bending, uniaxial  # noqa: E402

BEAM = dict(mesh="square", length=8.0, width=1.0, thickness=1.0, cell_size=1.0)


def test_uniaxial_tension_square_cells():
    """Square cells in tension: E_macro = D11 (the normal springs in series, no lateral coupling)
    and the tensile strength is σ_t."""
    mat = bond_material(sigma_t=0.6e6, cohesion=3e6)
    r = uniaxial(mat, "moment", mode="tension", **{**BEAM, "length": 6.0})
    report("uniaxial", E_rel=r["E"] / mat.d11 - 1, strength_rel=r["strength"] / mat.sigma_t - 1)
    # 1%: measured -0.1% (E, gauge strain from the cell centres) and +0.6% (strength: the end
    # springs also feel the drag and damping of the pull); a wrong D11 is off by 35%
    assert r["E"] == pytest.approx(mat.d11, rel=0.01)
    assert r["strength"] == pytest.approx(mat.sigma_t, rel=0.01)
    assert r["first_failure"]["mode"] == 1


def test_uniaxial_compression_of_square_cells_does_not_fail():
    """Faces normal to the load carry pure compression: no tension, no shear, no failure."""
    mat = bond_material(sigma_t=0.6e6, cohesion=0.6e6)
    r = uniaxial(mat, "moment", mode="compression", **{**BEAM, "length": 4.0}, omega_t_peak=20.0)
    assert r["strength"] is None and r["broken"]["points"] == 0
    assert r["E"] == pytest.approx(mat.d11, rel=0.01)


def test_bending_both_placements():
    """Three-point bending of an 8-cell beam (span 7 m): `moment` breaks at the beam-theory
    flexural stress σ_t, `corners` at ~3 σ_t with ~2.5× the flexural modulus (bending 3× stiffer,
    shear unchanged)."""
    mat = bond_material(sigma_t=0.6e6, cohesion=5e6)
    m = three_point_bending(mat, "moment", **BEAM)
    c = three_point_bending(mat, "corners", **BEAM)
    report("bending", flex_moment_rel=m["flexural_strength"] / mat.sigma_t - 1,
           flex_corners_ratio=c["flexural_strength"] / mat.sigma_t, Ef_moment=m["E_flex"] / mat.d11,
           Ef_corners=c["E_flex"] / mat.d11)
    # 2%: measured +0.3% (moment) and 3.009 (corners)
    assert m["flexural_strength"] == pytest.approx(mat.sigma_t, rel=0.02)
    assert c["flexural_strength"] == pytest.approx(3.0 * mat.sigma_t, rel=0.02)
    # flexural modulus (Euler-Bernoulli, no shear correction) for S/h = 7: the shear springs
    # (D11/D22 = 3.5) soften it by ~7%: measured 0.899 D11 (moment) and 2.38 D11 (corners)
    assert 0.85 * mat.d11 < m["E_flex"] < mat.d11
    assert c["E_flex"] / m["E_flex"] == pytest.approx(2.65, rel=0.05)


def test_sigma_t_for_target_flexural_strength():
    """"Which σ_t gives a flexural strength of 0.6 MPa for this mesh": moment → ≈ 0.6 MPa,
    corners → ≈ 0.2 MPa (the factor 3 of SPEC §4). Bisection on the virtual test."""
    mat = bond_material(sigma_t=1.0e6, cohesion=5e6)
    for placement, expect in (("moment", 0.6e6), ("corners", 0.2e6)):
        r = calibrate_sigma_t(0.6e6, mat, "flexural_strength", rtol=0.005, placement=placement, **BEAM)
        report(f"calibrate_{placement}", sigma_t=r["sigma_t"], achieved_rel=r["achieved"] / 0.6e6 - 1,
               n_runs=len(r["iterations"]))
        assert r["achieved"] == pytest.approx(0.6e6, rel=0.005)
        assert r["sigma_t"] == pytest.approx(expect, rel=0.02)
    # the CLI-friendly form returns plain numbers
    out = calibrate({"material": dict(young=5e9, poisson=0.3, sigma_t=0.6e6, cohesion=5e6), "test": "bending",
                     **BEAM})
    assert isinstance(out["flexural_strength"], float)


def test_mixed_bond_precision_gives_the_same_calibration():
    """The bond kernel's `mixed` precision (float32 per-point work, the default) leaves the
    calibrated beam properties where float64 puts them: same flexural modulus and strength, same
    failure."""
    mat = bond_material(sigma_t=0.6e6, cohesion=0.6e6)
    a = three_point_bending(mat, "moment", **BEAM, bond_precision="float64")
    b = three_point_bending(mat, "moment", **BEAM, bond_precision="mixed")
    report("mixed_calibration", E_rel=b["E_flex"] / a["E_flex"] - 1,
           strength_rel=b["flexural_strength"] / a["flexural_strength"] - 1)
    # 1e-6: float32 rounds the bond forces at ~1e-7 (measured 2.7e-8 and 2.3e-8); δ formed in
    # float32 (positions up to 8 m) would move the strains by ~5e-7 absolute, 0.5 % of the
    # failure strain here
    assert b["E_flex"] != a["E_flex"]  # the mixed kernel ran (it rounds in float32)
    assert b["E_flex"] == pytest.approx(a["E_flex"], rel=1e-6)
    assert b["flexural_strength"] == pytest.approx(a["flexural_strength"], rel=1e-6)
    assert b["first_failure"]["mode"] == a["first_failure"]["mode"]
    assert b["steps"] == a["steps"]
