"""Rejected input: each case raises its documented error, before any work is done, with a
message that names the offending field (and the shape, body, material, key or line)."""
from __future__ import annotations

import re

import numpy as np
import pytest
import trimesh

import dpdem_warp.simulator as simulator_module
from dpdem_warp import shapes
from dpdem_warp.builder import BuildError, ModelBuilder
from dpdem_warp.materials import Material, MaterialError
from dpdem_warp.scene import SceneError, parse_scene
from dpdem_warp.shapes import ShapeError
from dpdem_warp.simulator import SimulationError, Simulator
from dpdem_warp.timestep import TimeStepError


def ice(name="ice", density=900.0):
    return Material(name, density=density, young=1.0e8, poisson=0.3)


# ----------------------------------------------------------------------------- shapes


@pytest.mark.parametrize("polygon, what", [
    ([(0, 0), (1, 0), (0.3, 0.3), (1, 1), (0, 1)], r"not convex at vertex 2"),  # a dart: reflex turn at vertex 2
    (np.column_stack([np.cos(0.4 * np.pi * np.arange(5) * 2), np.sin(0.4 * np.pi * np.arange(5) * 2)]),
     r"self-intersecting"),  # a pentagram: convex turns only, but it winds around twice
    ([(0, 0), (1, 0), (1, 0), (0, 1)], r"vertex 2 repeats vertex 1"),
])
def test_non_convex_polygon(polygon, what):
    with pytest.raises(ShapeError, match=what) as err:
        shapes.extruded_polygon(polygon, 0.0, 1.0, 0.01, name="cell7")
    assert "'cell7'" in str(err.value)


def test_non_convex_mesh():
    """A closed cube mesh with the centre of its top face pushed 0.3 m in."""
    mesh = trimesh.creation.box((1.0, 1.0, 1.0)).subdivide()
    v = np.array(mesh.vertices)
    top = np.flatnonzero(np.isclose(v[:, 2], 0.5) & np.isclose(np.abs(v[:, :2]).sum(axis=1), 0.0))
    assert len(top) == 1
    v[top, 2] = 0.2
    with pytest.raises(ShapeError, match=r"'dented'.*mesh is not convex"):
        shapes.from_mesh(v, np.array(mesh.faces), 0.01, name="dented")


@pytest.mark.parametrize("make, inradius", [
    (lambda r: shapes.box((1.0, 1.0, 0.2), r, name="slab"), 0.1),
    (lambda r: shapes.regular_prism(6, 0.5, 1.0, r, name="slab"), 0.5 * np.sqrt(3) / 2),
    (lambda r: shapes.convex_hull(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float), r, name="slab"),
     1.0 / (3.0 + np.sqrt(3.0))),  # inradius of the unit corner tetrahedron: 3V / area
])
@pytest.mark.parametrize("factor", [1.0, 1.5])
def test_radius_not_below_inradius(make, inradius, factor):
    """r = inradius (P would have no volume) and r > inradius are both refused; the message names
    the radius, the inradius and the shape."""
    with pytest.raises(ShapeError, match=r"'slab': radius=.* must be < inradius") as err:
        make(factor * inradius)
    assert f"{inradius:g}" in str(err.value)
    make(0.9 * inradius)  # just below is fine


# ----------------------------------------------------------------------------- builder


@pytest.mark.parametrize("density", [0.0, -900.0])
def test_non_positive_density(density):
    b = ModelBuilder()
    with pytest.raises(MaterialError, match=r"material 'slush': density=.* must be > 0"):
        b.add_material(ice("slush", density))
    assert b.materials.materials == []


def test_zero_mass_body():
    """A material that bypassed validation still cannot make a massless body: add_body checks the
    mass itself and names the body."""
    b = ModelBuilder()
    b.materials.materials.append(ice("slush", 0.0))
    with pytest.raises(BuildError, match=r"body 'floe3': mass=0.0 kg must be > 0"):
        b.add_body(shapes.box((1.0, 1.0, 1.0), 0.05), 0, name="floe3")
    assert b.bodies == []


def test_unknown_body_kind():
    b = ModelBuilder()
    m = b.add_material(ice())
    with pytest.raises(BuildError, match=r"body 'raft': kind='floating' must be one of"):
        b.add_body(shapes.box((1.0, 1.0, 1.0), 0.05), m, kind="floating", name="raft")
    if hasattr(b, "add_bodies"):
        with pytest.raises(BuildError, match=r"kind='floating'"):
            b.add_bodies(shapes.box((1.0, 1.0, 1.0), 0.05), np.zeros((3, 3)), m, kind="floating")
    assert b.bodies == []


@pytest.mark.parametrize("q", [(0.0, 0.0, 0.0, 2.0), (0.1, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 0.0)])
def test_non_unit_quaternion(q):
    b = ModelBuilder()
    m = b.add_material(ice())
    with pytest.raises(BuildError, match=r"body 'tilted': orientation .* must be a unit quaternion"):
        b.add_body(shapes.box((1.0, 1.0, 1.0), 0.05), m, orientation=q, name="tilted")
    assert b.bodies == []


# ----------------------------------------------------------------------------- time step


def two_cubes():
    b = ModelBuilder(gravity=(0.0, 0.0, -9.81))
    m = b.add_material(ice())
    cube = shapes.box((0.5, 0.5, 0.5), 0.02, name="cube")
    for k in range(4):
        b.add_body(cube, m, position=(3.0 * k, 0.0, 0.0), name=f"cube{k}")
    return b.finalize("cpu")


@pytest.fixture
def no_pipeline(monkeypatch):
    """Fail if the Simulator gets as far as building its collision pipeline (the first real work)."""
    def refuse(*args, **kwargs):
        raise AssertionError("the collision pipeline was built before the input was checked")
    monkeypatch.setattr(simulator_module, "CollisionPipeline", refuse)


def test_dt_above_stable_limit(no_pipeline):
    model, state = two_cubes()
    limit = simulator_module.contact_time_step(model, 1.0)
    with pytest.raises(TimeStepError, match=r"dt=.* s is above the stable limit") as err:
        Simulator(model, state, dt=1.5 * limit, reference_speed=1.0)
    assert f"{limit:.4g}" in str(err.value)


@pytest.mark.parametrize("dt", [0.0, -1.0e-4])
def test_dt_not_positive(no_pipeline, dt):
    model, state = two_cubes()
    with pytest.raises(TimeStepError, match=rf"dt={re.escape(str(dt))} s must be > 0"):
        Simulator(model, state, dt=dt, reference_speed=1.0)


@pytest.mark.parametrize("factor", [0.0, 1.5])
def test_dt_factor_out_of_range(no_pipeline, factor):
    model, state = two_cubes()
    with pytest.raises(TimeStepError, match=r"dt_factor=.* must be in \(0, 1\]"):
        Simulator(model, state, dt_factor=factor, reference_speed=1.0)


# ----------------------------------------------------------------------------- NaN during a run


def poison(sim, body):
    v = sim.state.v.numpy().copy()
    v[body, 1] = np.nan
    sim.state.v.assign(v)


def test_nan_names_body_and_step():
    """Body 2 (isolated, 3 m from the others) gets a NaN velocity after 10 steps: stepping on
    raises on step 11, naming body 2 and step 11."""
    model, state = two_cubes()
    sim = Simulator(model, state, reference_speed=1.0)
    for _ in range(10):
        sim.step()
    sim.check()
    poison(sim, 2)
    with pytest.raises(SimulationError, match=r"body 2 \('cube2'\) at step 11\b"):
        sim.run(5)  # shorter than a block: one step and one check at a time


NAN_STEP = (
    "kernels/integration.py integrate_body, 'if not wp.isfinite(s): errors[ERR_NAN_BODY] = i + 1; "
    "errors[ERR_NAN_STEP] = step[0]': the flags are rewritten at every step the body stays "
    "non-finite, and Simulator.check() runs once per block (50 steps, always on a GPU with graphs), so "
    "the message names the LAST step of the block (here 60, not 11); a NaN that spreads through "
    "contacts can also overwrite the body index. Record only the first: write when "
    "errors[ERR_NAN_BODY] == 0 (atomic_cas from 0 on the device).")



def test_nan_inside_a_block_names_the_first_bad_step():
    """The same NaN, but run in whole blocks of 50 steps: the message must still name step 11."""
    model, state = two_cubes()
    sim = Simulator(model, state, reference_speed=1.0)
    for _ in range(10):
        sim.step()
    poison(sim, 2)
    with pytest.raises(SimulationError) as err:
        sim.run(100)
    assert re.search(r"body 2 \('cube2'\)", str(err.value))
    assert re.search(r"at step 11\b", str(err.value)), str(err.value)


# ----------------------------------------------------------------------------- scene files


SCENE_HEAD = '[scene]\nname = "t"\n\n'


@pytest.mark.parametrize("body, key, line, what", [
    ("[simulation]\nduration = 1.0\ndt_factr = 0.1\n", "dt_factr", 6, "unknown key 'dt_factr' in [simulation]"),
    ("[simulation]\nduration = 1.0\ndt_factor = 1.5\n", "dt_factor", 6,
     "dt_factor=1.5 is out of range: allowed (0, 1]"),
    ("[contact]\nrebuild_interval = 0\n", "rebuild_interval", 5, "rebuild_interval=0 is out of range"),
    ('[[materials]]\nname = "ice"\ndensity = 900.0\nyoung = 1e8\n\n[[materials]]\nname = "slush"\ndensity = -5.0\n'
     'young = 1e8\n', "density", 11, "[[materials]] #2 density=-5.0 is out of range: allowed > 0 kg/m^3"),
    ('[[bodies]]\nshape = "cube"\nmaterial = "ice"\ncolour = "red"\n', "colour", 7,
     "unknown key 'colour' in [[bodies]] #1"),
    ('[[bodies]]\nshape = "cube"\nmaterial = "ice"\nkind = "floating"\n', "kind", 7,
     "[[bodies]] #1 kind='floating' is out of range"),
    ('[[shapes]]\nname = "c"\ntype = "box"\nradius = -0.01\n', "radius", 7, "radius=-0.01 is out of range"),
])
def test_scene_errors_name_key_and_line(body, key, line, what):
    text = SCENE_HEAD + body
    assert text.splitlines()[line - 1].startswith(key)  # the test's own line numbers are right
    with pytest.raises(SceneError) as err:
        parse_scene(text, "ice.toml")
    msg = str(err.value)
    assert msg.startswith(f"ice.toml:{line}:"), msg
    assert what in msg, msg


def test_scene_unknown_table():
    with pytest.raises(SceneError, match=r"ice.toml:4: unknown table \[solver\]"):
        parse_scene(SCENE_HEAD + "[solver]\nsteps = 3\n", "ice.toml")
