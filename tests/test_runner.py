"""Runner outputs: USD timeline against the simulator's state, HDF5 schema and units, the phase
output protocol, loads against state.f, NaN failure handling, a SIGKILLed run's file, and a
resumed run that matches an uninterrupted one record for record."""
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest
from pxr import Usd, UsdGeom

from dpdem_warp.io.results import open_results
from dpdem_warp.outputs import kinetic_energy
from dpdem_warp.runner import OutputOptions, Runner, RunError, build_simulator, run_scene
from dpdem_warp.scene import load_scene
from dpdem_warp.simulator import SimulationError

TINY = Path(__file__).parent / "scenes" / "tiny.toml"
ROOT = Path(__file__).parent.parent


@pytest.fixture(scope="module")
def cfg():
    return load_scene(TINY)


def _runner(cfg, out, phases=(), **opts):
    sim, _ = build_simulator(cfg, "cpu", phases=list(phases))
    o = OutputOptions.from_scene(cfg, **opts)
    return sim, Runner(sim, out, o, scene_text=cfg.text, scene_name="tiny", progress=False)


def _datasets(path):
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda n, o: out.__setitem__(n, (o[()], dict(o.attrs))) if isinstance(o, h5py.Dataset) else None)
    return out


# --------------------------------------------------------------------------------- USD


def test_usd_timeline_matches_simulator_state(cfg, tmp_path):
    sim, runner = _runner(cfg, tmp_path / "run")
    seen = {}

    def grab(s):
        st = s.state.numpy()
        seen[s.steps_done] = (st["x"].copy(), st["q"].copy())

    with runner:
        runner.run(steps=200, callback=grab, every=50)
    stage = Usd.Stage.Open(str(tmp_path / "run" / "timeline.usd"))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    inst = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/Ice"))
    assert inst
    kind = sim.model.body_kind
    body_index = np.array(inst.GetPrim().GetAttribute("dpdem:bodyIndex").Get())
    assert np.array_equal(body_index, np.flatnonzero(kind != 1))  # dynamic + kinematic bodies are instances
    # one prototype per shape used by an instance (cube, paddle), one static mesh per fixed wall
    assert len(inst.GetPrototypesRel().GetTargets()) == 2
    walls = [p for p in stage.GetPrimAtPath("/World/Structure").GetChildren()]
    assert len(walls) == int(np.sum(kind == 1)) == 5 and all(p.IsA(UsdGeom.Mesh) for p in walls)
    # 200 steps, a frame every 50: frames at steps 0, 50, ..., 200 -> time codes 0..4
    assert stage.GetTimeCodesPerSecond() == pytest.approx(1.0 / (50 * sim.dt))
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0.0, 4.0)
    assert inst.GetPositionsAttr().GetTimeSamples() == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert len(list((tmp_path / "run" / "timeline_clips").glob("chunk_*.usdc"))) == 3  # 2 frames per chunk
    for step in (50, 100, 200):
        tc = step / 50
        x, q = seen[step]
        pos = np.array(inst.GetPositionsAttr().Get(tc))
        ori = np.array(inst.GetOrientationsAttr().Get(tc)).astype(float)
        np.testing.assert_allclose(pos, x[body_index], rtol=0, atol=1e-6)  # float32
        np.testing.assert_allclose(ori, q[body_index], rtol=0, atol=1e-3)  # float16 (quath)
    # the kinematic paddle moves with its prescribed velocity
    paddle = list(body_index).index(sim.model.body_names.index("paddle"))
    p0, p4 = (np.array(inst.GetPositionsAttr().Get(t))[paddle] for t in (0.0, 4.0))
    assert p4[0] - p0[0] == pytest.approx(1.0 * 200 * sim.dt, rel=1e-5)
    colors = np.array(inst.GetPrim().GetAttribute("primvars:displayColor").Get(2.0))
    assert colors.shape == (len(body_index), 3)


def test_water_plane_when_the_scene_floats(cfg, tmp_path):
    sim, _ = build_simulator(cfg, "cpu")
    with Runner(sim, tmp_path / "w", OutputOptions.from_scene(cfg), progress=False, water={"z": 0.1}) as r:
        r.run(steps=50)
    stage = Usd.Stage.Open(str(tmp_path / "w" / "timeline.usd"))
    z = np.array(UsdGeom.Mesh(stage.GetPrimAtPath("/World/Water")).GetPointsAttr().Get())[:, 2]
    assert np.all(z == pytest.approx(0.1))
    with h5py.File(tmp_path / "w" / "results.h5") as f:
        assert f.attrs["water_z"] == pytest.approx(0.1)


# --------------------------------------------------------------------------------- HDF5


def test_results_schema_units_and_metadata(cfg, tmp_path):
    sim, runner = _runner(cfg, tmp_path / "run")
    with runner:
        summary = runner.run(steps=200)
    assert summary.status == "completed"
    path = tmp_path / "run" / "results.h5"
    ds = _datasets(path)
    for name, (_, attrs) in ds.items():
        assert "units" in attrs, f"{name} has no units"
    with open_results(path) as r:
        md = r.metadata
        assert r.scene_config == cfg.text
        assert md["status"] == "completed" and md["steps_done"] == 200
        assert md["dt"] == sim.dt and md["n_bodies"] == sim.model.n_bodies and md["device"] == "cpu"
        assert md["format"] == "dpdem_warp.results"
        names = [sim.model.body_names[i] for i in np.flatnonzero(sim.model.body_kind != 0)]
        assert sorted(p.split("/")[1] for p in r.series() if p.startswith("loads/")) == sorted(names)
        load = r.get_series("loads/floor")
        assert load.columns == ["t", "Fx", "Fy", "Fz", "Mx", "My", "Mz"]
        assert load.units == ["s", "N", "N", "N", "N*m", "N*m", "N*m"]
        assert len(load.data) == 200 and np.allclose(load.column("t"), np.arange(200) * sim.dt)
        assert load.column("Fz").min() < 0  # cubes press the floor down
        e = r.get_series("energy/budget")
        assert e.columns[:4] == ["t", "kinetic_translational", "kinetic_rotational", "potential_gravity"]
        assert set(e.units[1:]) == {"J"} and len(e.data) == 21  # every 10 steps, 0..200
        assert [s for s, _ in r.snapshots()] == [0, 50, 100, 150, 200]
        snap = r.get_snapshot(200)
        assert snap["positions"][1] == "m" and snap["velocities"][1] == "m/s"
        # energy row at step 200 equals the kinetic energy of the final state
        st = sim.state.numpy()
        ke = kinetic_energy(sim.model, st)
        assert e.data[-1, 1] == pytest.approx(ke["kinetic_translational"], rel=1e-12)
        assert e.data[-1, 2] == pytest.approx(ke["kinetic_rotational"], rel=1e-12)
    with h5py.File(path) as f:
        assert list(f["model/bodies/name"].asstr()[()]) == sim.model.body_names
        assert len(f["model/shapes"]) == len(sim.model.shapes)


def test_xdmf_sidecar(cfg, tmp_path):
    import xml.etree.ElementTree as ET

    sim, runner = _runner(cfg, tmp_path / "run", xdmf=True)
    with runner:
        runner.run(steps=100)
    grids = ET.parse(tmp_path / "run" / "results.xdmf").getroot().findall(".//Grid[@GridType='Uniform']")
    assert [g.get("Name") for g in grids] == ["step_0", "step_50", "step_100"]


def test_loads_equal_state_forces(cfg, tmp_path):
    """Row t = s*dt holds state.f / state.t of the structures as left by step s -> s+1."""
    sim, runner = _runner(cfg, None)
    seen = {}
    ids = np.flatnonzero(sim.model.body_kind != 0)

    def grab(s):
        st = s.state.numpy()
        seen[s.steps_done - 1] = (st["f"][ids].copy(), st["t"][ids].copy())

    runner.run(steps=150, callback=grab, every=30)
    hist = runner.load_history()
    names = [sim.model.body_names[i] for i in ids]
    for counter, (f, t) in seen.items():
        for k, name in enumerate(names):
            h = hist[name]
            row = int(np.flatnonzero(np.isclose(h["t"], counter * sim.dt))[0])
            assert np.array_equal(h["force"][row], f[k]) and np.array_equal(h["moment"][row], t[k])
    assert len(hist["floor"]["t"]) == 150
    runner.close()


class _ToyBonds:
    """Stands in for the bond phase: implements the whole output protocol of dpdem_warp.outputs."""

    name = "toybonds"

    def __init__(self):
        self.broken = 0
        self.pending = []

    def apply(self, sim):
        pass

    def output_series(self, sim):
        if sim.steps_done and sim.steps_done % 40 == 0:
            self.broken += 1
            self.pending.append((sim.steps_done, sim.time, self.broken - 1, "tension"))
        return {"broken_bonds": (self.broken, "1"), "intact_fraction": (1 - 0.01 * self.broken, "1")}

    def drain_events(self, sim):
        recs = np.array(self.pending, dtype=[("step", "i8"), ("t", "f8"), ("bond", "i4"), ("mode", "S8")])
        self.pending = []
        return {"breakage": (recs, {"step": "1", "t": "s", "bond": "1", "mode": ""})}

    def energy(self, sim):
        return {"bond_elastic": 0.5, "bond_dissipated": 0.25 * self.broken}

    def snapshot_fields(self, sim):
        n = sim.model.n_bodies
        return {"fragment": (np.arange(n) % 3, "1"), "damage": (np.linspace(0, 1, n), "1")}

    def checkpoint_scalars(self):
        return {"broken": self.broken}

    def restore_scalars(self, d):
        self.broken = int(d["broken"])


def test_phase_output_protocol(cfg, tmp_path):
    sim, runner = _runner(cfg, tmp_path / "run", phases=[_ToyBonds()])
    with runner:
        runner.run(steps=200)
    with open_results(tmp_path / "run" / "results.h5") as r:
        s = r.get_series("phases/toybonds")
        assert s.columns == ["t", "broken_bonds", "intact_fraction"] and s.units == ["s", "1", "1"]
        assert s.data[-1, 1] == 5
        ev = r.get_events("breakage")
        assert list(ev.column("step")) == [40, 80, 120, 160, 200] and ev.units == ["1", "s", "1", ""]
        e = r.get_series("energy/budget")
        assert "bond_elastic" in e.columns and "bond_dissipated" in e.columns
        assert e.data[-1, e.columns.index("total")] == pytest.approx(np.sum(e.data[-1, 1:-1]))
        snap = r.get_snapshot(100)
        assert np.array_equal(snap["fragment"][0], np.arange(sim.model.n_bodies) % 3)
    # USD colours follow the damage field (red end for damage 1), structures grey
    stage = Usd.Stage.Open(str(tmp_path / "run" / "timeline.usd"))
    inst = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/Ice"))
    c = np.array(inst.GetPrim().GetAttribute("primvars:displayColor").Get(1.0))
    ids = np.array(inst.GetPrim().GetAttribute("dpdem:bodyIndex").Get())
    dyn = sim.model.body_kind[ids] == 0
    assert np.all(np.diff(c[dyn][:, 2]) <= 1e-6)  # blue falls as damage rises


# --------------------------------------------------------------------------------- failures


class _PoisonPhase:
    """Makes body 7's velocity NaN at step 60 (as a blown-up contact would)."""

    def __init__(self, body=7, step=60):
        self.body, self.step = body, step

    def apply(self, sim):
        if sim.steps_done == self.step:  # launched directly on the CPU (no graph), so the host sees the step
            v = sim.state.v.numpy()
            v[self.body, 0] = np.nan
            sim.state.v.assign(v)


def test_nan_stops_the_run_keeps_outputs_and_names_body_and_step(cfg, tmp_path):
    sim, runner = _runner(cfg, tmp_path / "run", phases=[_PoisonPhase()])
    with pytest.raises(SimulationError, match=r"body 7 .* at step 61"):
        runner.run(steps=200)
    with open_results(tmp_path / "run" / "results.h5") as r:
        assert r.metadata["status"] == "failed"
        assert "body 7" in r.metadata["status_message"]
        assert len(r.get_series("loads/floor").data) >= 60
        assert [s for s, _ in r.snapshots()] == [0, 50]
    st = json.loads((tmp_path / "run" / "status.json").read_text())
    assert st["status"] == "failed" and "body 7" in st["message"]
    assert Usd.Stage.Open(str(tmp_path / "run" / "timeline.usd"))  # closed cleanly, frames 0 and 50


def test_refuses_to_overwrite_and_to_resume_nothing(cfg, tmp_path):
    sim, r = _runner(cfg, tmp_path / "run")
    r.run(steps=10)
    r.close()
    with pytest.raises(RunError, match="--resume"):
        _runner(cfg, tmp_path / "run")
    sim2, _ = build_simulator(cfg, "cpu")
    with pytest.raises(RunError, match="cannot resume"):
        Runner(sim2, tmp_path / "empty", progress=False, resume=True)


# --------------------------------------------------------------------------------- SIGKILL + resume

_KILLER = textwrap.dedent("""
    import os, signal, sys
    import warp as wp
    wp.config.log_level = wp.LOG_ERROR
    from dpdem_warp.runner import run_scene

    def die(sim):
        if sim.steps_done >= int(sys.argv[3]):
            os.kill(os.getpid(), signal.SIGKILL)

    run_scene(sys.argv[1], sys.argv[2], device="cpu", steps=200, progress=False, callback=die, every=10,
              flush_interval=0.0, checkpoint_interval=1e-9)
""")


def test_sigkill_leaves_readable_file_and_resume_matches_straight_run(cfg, tmp_path):
    straight = tmp_path / "straight"
    run_scene(cfg, straight, device="cpu", steps=200, progress=False)
    killed = tmp_path / "killed"
    script = tmp_path / "killer.py"
    script.write_text(_KILLER)
    p = subprocess.run([sys.executable, str(script), str(TINY), str(killed), "130"], capture_output=True, text=True,
                       timeout=120, cwd=ROOT)
    assert p.returncode == -9, p.stderr
    status = json.loads((killed / "status.json").read_text())  # written after the last flush
    assert status["status"] == "running" and status["saved_step"] >= 120
    ref = _datasets(straight / "results.h5")
    got = _datasets(killed / "results.h5")  # opens: the file survived SIGKILL
    for table, rows in status["tables"].items():
        if table.startswith("run/"):
            continue
        have = got[table][0]
        assert len(have) >= rows, table  # every flushed record is there
        assert np.array_equal(have, ref[table][0][: len(have)]), table  # and equals the uninterrupted run
    with h5py.File(killed / "results.h5") as f:
        assert sorted(int(g.attrs["step"]) for g in f["snapshots"].values()) == [0, 50, 100]
    assert Usd.Stage.Open(str(killed / "timeline.usd"))  # finished chunks survive too
    # resume from the checkpoint the killed run left, in a new process, to the same end
    p = subprocess.run([sys.executable, "-m", "dpdem_warp.cli", "run", str(TINY), "--out", str(killed), "--resume",
                        "--no-progress"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    got = _datasets(killed / "results.h5")
    for name, (a, _) in ref.items():
        if not name.startswith("run/"):
            assert name in got and np.array_equal(got[name][0], a), name
    with h5py.File(straight / "checkpoint.h5") as fa, h5py.File(killed / "checkpoint.h5") as fb:
        fa["arrays"].visititems(lambda n, o: None if not isinstance(o, h5py.Dataset)
                                else np.testing.assert_array_equal(o[()], fb["arrays"][n][()], err_msg=n))
    sa, sb = (Usd.Stage.Open(str(d / "timeline.usd")) for d in (straight, killed))
    ua, ub = (UsdGeom.PointInstancer(s.GetPrimAtPath("/World/Ice")) for s in (sa, sb))
    assert ua.GetPositionsAttr().GetTimeSamples() == ub.GetPositionsAttr().GetTimeSamples() == [0, 1, 2, 3, 4]
    for tc in (0.0, 2.0, 4.0):
        assert np.array_equal(np.array(ua.GetPositionsAttr().Get(tc)), np.array(ub.GetPositionsAttr().Get(tc)))


def test_in_memory_run_and_api_entry_points():
    from dpdem_warp import shapes
    from dpdem_warp.api import PowerLaw, Scene, run

    scene = Scene("api_small", gravity=(0.0, 0.0, 0.0), seed=2)
    ice = scene.material("ice", density=917.0, young=5e8, restitution=0.3)
    steel = scene.material("steel", density=7850.0, young=2e9)
    floes = scene.add_floe_field(ice, region=(0.0, -12.0, 30.0, 12.0), thickness=0.5, n_floes=30,
                                 sizes=PowerLaw(1.5, 4.0, 2.0), velocity=(-1.0, 0.0, 0.0))
    ship = scene.add_ship(steel, length=12.0, beam=4.0, depth=2.0, position=(-6.0, 0.0), speed=2.0)
    pier = scene.add_structure(shapes.box((1.0, 1.0, 2.0), 0.02, name="pier"), steel, position=(15.0, 20.0, 0.0))
    assert len(floes) == 30 and ship == 30 and pier == 31 and scene.n_bodies == 32
    assert len(scene.builder.shapes) <= 12 * 8 + 2
    sim = scene.simulator("cpu")
    x0 = sim.state.numpy()["x"][ship].copy()  # numpy() of a CPU array is a view
    calls = []
    r = run(sim, None, scene=scene, steps=120, callback=lambda s: calls.append(s.steps_done), every=40,
            progress=False)
    assert calls == [40, 80, 120] and r.summary.status == "completed"
    st = sim.state.numpy()
    assert st["x"].shape == (32, 3)
    assert st["x"][ship, 0] - x0[0] == pytest.approx(2.0 * 120 * sim.dt, rel=1e-9)  # kinematic: prescribed
    h = r.load_history()
    assert set(h) == {"ship", "pier"} and h["ship"]["force"].shape == (120, 3)
    assert "add_floe_field" in scene.config_text()


def test_ship_in_broken_ice_example_runs_small(tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("ship_example", ROOT / "examples" / "ship_in_broken_ice.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    runner = mod.main(["--floes", "60", "--steps", "200", "--device", "cpu", "--out", str(tmp_path / "ship"),
                       "--every", "100"])
    assert runner.summary.status == "completed" and runner.summary.steps_done == 200
    with open_results(tmp_path / "ship" / "results.h5") as r:
        assert "loads/ship" in r.series() and r.metadata["n_bodies"] == 61
        assert r.metadata["water_z"] == 0.0


def _pulled_sheet():
    """A 4 × 2 bonded sheet (dpdem_warp.bonds) whose halves move apart: the middle bonds break."""
    from dpdem_warp.api import Scene
    from dpdem_warp.bonds import BondMaterial
    from dpdem_warp.sheet import square_sheet

    scene = Scene("pull", gravity=(0.0, 0.0, 0.0))
    ice = scene.material("ice", density=900.0, young=5e9, restitution=0.5)
    scene.add_sheet(square_sheet(4.0, 2.0, 1.0, 1.0, z_bottom=-0.5), ice, 0.02,
                    bonds=BondMaterial(young=5e9, poisson=0.3, sigma_t=0.6e6, cohesion=0.6e6))
    sim = scene.simulator("cpu", reference_speed=2.0)
    x = sim.state.numpy()["x"]
    v = np.zeros_like(x)
    v[:, 0] = np.where(x[:, 0] > 2.0, 1.0, -1.0)
    sim.state.v.assign(v)
    return scene, sim


def test_add_sheet_bond_precision_reaches_the_bond_phase():
    """add_sheet's bond_precision: checked when the sheet is added (before any build), and the
    bond phase the simulator gets runs that precision (the default: mixed)."""
    from dpdem_warp.api import ApiError, Scene
    from dpdem_warp.bonds import BondMaterial, BondPhase
    from dpdem_warp.sheet import square_sheet

    def sheet(**kw):
        scene = Scene("sheet", gravity=(0.0, 0.0, 0.0))
        ice = scene.material("ice", density=900.0, young=5e9, restitution=0.5)
        scene.add_sheet(square_sheet(2.0, 1.0, 1.0, 1.0, z_bottom=-0.5), ice, 0.02,
                        bonds=BondMaterial(young=5e9, poisson=0.3, sigma_t=0.6e6, cohesion=0.6e6), **kw)
        return [p for p in scene.simulator("cpu").phases if isinstance(p, BondPhase)][0]

    assert sheet().precision == "mixed"
    assert sheet(bond_precision="float64").precision == "float64"
    with pytest.raises(ApiError, match=r"bond_precision='half' must be one of \('float64', 'mixed'\)"):
        sheet(bond_precision="half")


def test_bond_phase_outputs_and_bit_identical_resume(tmp_path):
    from dpdem_warp.api import run

    opts = dict(output_interval=1e-4 * 6.5, series_interval=6.5e-5)
    scene, sim = _pulled_sheet()
    run(sim, tmp_path / "straight", scene=scene, steps=400, progress=False, **opts)
    with open_results(tmp_path / "straight" / "results.h5") as r:
        b = r.get_series("phases/bonds")
        assert b.columns == ["t", "broken_bonds", "broken_points", "intact_bonds"]
        assert b.data[-1, 1] == 2 and b.data[-1, 3] == 8  # the two bonds across the middle
        ev = r.get_events("breakage")
        assert len(ev.data) == 8 and set(ev.column("mode")) == {1}  # 4 points each, in tension
        assert ev.units[ev.columns.index("sigma")] == "Pa"
        assert "bond_elastic" in r.get_series("energy/budget").columns
        last = r.get_snapshot(r.snapshots()[-1][0])
        assert len(np.unique(last["fragment"][0])) == 2 and last["damage"][0].max() > 0
    # pictures coloured by damage and by fragment (what a user without a USD viewer looks at)
    from dpdem_warp import plots

    res = tmp_path / "straight" / "results.h5"
    for mode in ("damage", "fragment"):
        assert Path(plots.plot_field(res, tmp_path / f"{mode}.png", view="top", color=mode)).stat().st_size > 0
    assert Path(plots.animate_field(res, tmp_path / "a.gif", max_frames=3)).stat().st_size > 0
    # half the run, then a fresh simulator resumes from the checkpoint: identical records
    scene, sim = _pulled_sheet()
    run(sim, tmp_path / "resumed", scene=scene, steps=150, progress=False, **opts)
    scene, sim = _pulled_sheet()
    run(sim, tmp_path / "resumed", scene=scene, steps=250, progress=False, resume=True, **opts)
    a, b = _datasets(tmp_path / "straight" / "results.h5"), _datasets(tmp_path / "resumed" / "results.h5")
    for name, (arr, _) in a.items():
        if not name.startswith("run/"):
            assert np.array_equal(arr, b[name][0]), name
