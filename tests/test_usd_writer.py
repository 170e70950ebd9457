"""UsdTimelineWriter: stage layout, time samples, quaternion order, chunking."""

import numpy as np
import pytest
from pxr import Gf, Usd, UsdGeom

from dpdem_warp.io.usd_timeline import INSTANCER, UsdTimelineWriter

# Tetrahedron in the body frame [m].
TET = (np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]),
       np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]]))
S = np.sqrt(0.5)
N = 5
FPS = 10.0


def _frames(n_frames, seed=0):
    """Random poses near 100 m from the origin (float32 spacing 7.6e-6 m there)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_frames):
        pos = rng.uniform(-120.0, 120.0, (N, 3))
        q = rng.normal(size=(N, 4))
        out.append((pos, q / np.linalg.norm(q, axis=1, keepdims=True)))
    return out


def _write(path, frames, frames_per_chunk=3, close=True, **frame_kw):
    w = UsdTimelineWriter(path, [("tet", *TET), ("tet b", *TET)], [0, 1, 0, 1, 0], fps=FPS,
                          frames_per_chunk=frames_per_chunk, title="test run")
    w.add_static_mesh("cone", *TET, color=(0.8, 0.2, 0.2), position=(1.0, 2.0, -3.0),
                      orientation_xyzw=(0.0, 0.0, S, S))
    w.add_water_plane((0.0, 0.0), (400.0, 300.0))
    for k, (pos, q) in enumerate(frames):
        w.write_frame(0.1 * k, pos, q, **{key: v[k] for key, v in frame_kw.items()})
    if close:
        w.close()
    return w


def test_stage_layout_and_time_range(tmp_path):
    path = str(tmp_path / "run.usda")
    _write(path, _frames(10))
    stage = Usd.Stage.Open(path)
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == FPS and stage.GetFramesPerSecond() == FPS
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0.0, 9.0)
    inst = UsdGeom.PointInstancer(stage.GetPrimAtPath(INSTANCER))
    assert inst
    targets = [str(p) for p in inst.GetPrototypesRel().GetTargets()]
    assert targets == [f"{INSTANCER}/Prototypes/tet", f"{INSTANCER}/Prototypes/tet_b"]
    assert all(stage.GetPrimAtPath(t).IsA(UsdGeom.Mesh) for t in targets)
    assert list(inst.GetProtoIndicesAttr().Get()) == [0, 1, 0, 1, 0]
    assert stage.GetPrimAtPath("/World/Structure/cone").IsA(UsdGeom.Mesh)
    water = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Water"))
    z = np.array(water.GetPointsAttr().Get())[:, 2]
    assert np.all(z == 0.0)
    # 10 frames over 4 chunk files (3+3+3+1), all visible from the root stage.
    assert len(list((tmp_path / "run_clips").glob("chunk_*.usdc"))) == 4
    for attr in (inst.GetPositionsAttr(), inst.GetOrientationsAttr()):
        assert attr.GetTimeSamples() == [float(k) for k in range(10)]


def test_positions_orientations_round_trip(tmp_path):
    path = str(tmp_path / "run.usd")
    frames = _frames(10, seed=1)
    _write(path, frames)
    stage = Usd.Stage.Open(path)  # keep a reference: prims die with their stage
    inst = UsdGeom.PointInstancer(stage.GetPrimAtPath(INSTANCER))
    for k in (0, 2, 3, 7, 9):  # both sides of chunk boundaries
        pos, q = frames[k]
        got = np.array(inst.GetPositionsAttr().Get(float(k)), dtype=np.float64)
        # float64 -> float32 rounds to nearest: exact match, error <= half a float32 step.
        assert np.array_equal(got, pos.astype(np.float32))
        assert np.all(np.abs(got - pos) <= 0.5 * np.spacing(np.abs(pos).astype(np.float32)))
        quats = inst.GetOrientationsAttr().Get(float(k))
        real = np.array([g.GetReal() for g in quats], dtype=np.float64)
        imag = np.array([list(g.GetImaginary()) for g in quats], dtype=np.float64)
        # quath keeps float16 components (step 4.9e-4 near 1).
        np.testing.assert_array_equal(real, q[:, 3].astype(np.float16))
        np.testing.assert_array_equal(imag, q[:, :3].astype(np.float16))


def test_quaternion_order_through_instance_transforms(tmp_path):
    """x,y,z,w input must rotate a prototype vertex as Warp's quaternion does."""
    path = str(tmp_path / "rot.usda")
    pos = np.array([[10.0, 0, 0], [0, 20.0, 0], [0, 0, -1.0], [5.0, 5.0, 5.0], [0.0, 0, 0]])
    q = np.array([[0, 0, S, S],       # +90 deg about z: x -> y
                  [S, 0, 0, S],       # +90 deg about x: y -> z, x fixed
                  [0, S, 0, S],       # +90 deg about y: x -> -z
                  [0.5, 0.5, 0.5, 0.5],  # +120 deg about (1,1,1): x -> y
                  [0, 0, 0, 1.0]])
    _write(path, [(pos, q)])
    stage = Usd.Stage.Open(path)  # keep a reference: prims die with their stage
    inst = UsdGeom.PointInstancer(stage.GetPrimAtPath(INSTANCER))
    xforms = inst.ComputeInstanceTransformsAtTime(0.0, 0.0)
    # images of the prototype vertices (1,0,0), (0,1,0), (0,0,1) under each rotation
    rot = {0: [[0, 1, 0], [-1, 0, 0], [0, 0, 1]],
           1: [[1, 0, 0], [0, 0, 1], [0, -1, 0]],
           2: [[0, 0, -1], [0, 1, 0], [1, 0, 0]],
           3: [[0, 1, 0], [0, 0, 1], [1, 0, 0]],
           4: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}
    for i in range(N):
        for vertex, image in zip(TET[0][1:], rot[i]):
            world = np.array(xforms[i].Transform(Gf.Vec3d(*vertex)))
            # tolerance: float16 quaternion components (unit vertex, ~1e-3 m)
            np.testing.assert_allclose(world, pos[i] + np.array(image, float), atol=2e-3)


def test_colors_and_visibility_held_across_chunks(tmp_path):
    path = str(tmp_path / "col.usda")
    frames = _frames(7)
    red = np.tile([1.0, 0.0, 0.0], (N, 1))
    colors = [None, red, None, None, None, red * 0.5, None]
    visible = [None, None, np.array([1, 0, 1, 1, 0], bool), None, None, None, None]
    _write(path, frames, colors=colors, visible=visible)
    stage = Usd.Stage.Open(path)  # keep a reference: prims die with their stage
    inst = UsdGeom.PointInstancer(stage.GetPrimAtPath(INSTANCER))
    pv = UsdGeom.PrimvarsAPI(inst).GetPrimvar("displayColor")
    assert pv.GetInterpolation() == UsdGeom.Tokens.vertex
    # frame 0 (before any colour) is left to USD: it holds the first sample backwards
    for k, expected in [(1, red), (2, red), (3, red), (4, red), (5, red * 0.5), (6, red * 0.5)]:
        np.testing.assert_allclose(np.array(pv.Get(float(k))), expected, rtol=1e-7)
    ids = inst.GetInvisibleIdsAttr()
    for k in (2, 3, 6):
        assert list(ids.Get(float(k))) == [1, 4]


def test_finished_chunks_readable_before_close(tmp_path):
    path = str(tmp_path / "crash.usda")
    frames = _frames(7)
    w = _write(path, frames, close=False)  # as if the run died after frame 6
    stage = Usd.Stage.Open(path)
    assert stage.GetEndTimeCode() == 5.0
    positions = UsdGeom.PointInstancer(stage.GetPrimAtPath(INSTANCER)).GetPositionsAttr()
    assert positions.GetTimeSamples() == [float(k) for k in range(6)]
    np.testing.assert_array_equal(np.array(positions.Get(5.0)), frames[5][0].astype(np.float32))
    with pytest.raises(ValueError):
        w.write_frame(0.3, *frames[0])  # time must increase
    del positions, stage


def test_start_time_and_fractional_time_codes(tmp_path):
    path = str(tmp_path / "t.usda")
    pos, q = _frames(1)[0]
    with UsdTimelineWriter(path, [("tet", *TET)], np.zeros(N, int), fps=24.0, start_time=1.0) as w:
        w.write_frame(1.0, pos, q)
        w.write_frame(1.01, pos + 1.0, q)  # time code 24.24
    stage = Usd.Stage.Open(path)
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (24.0, pytest.approx(24.24))
    attr = UsdGeom.PointInstancer(stage.GetPrimAtPath(INSTANCER)).GetPositionsAttr()
    assert attr.GetTimeSamples() == [24.0, pytest.approx(24.24)]
