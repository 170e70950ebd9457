"""USD timeline of a simulation: rigid bodies as one ``UsdGeomPointInstancer``.

Frames and units: z up, SI (metres, seconds), stage ``metersPerUnit = 1``; the
water surface is z = 0. Body poses are world-frame positions [m] and unit
quaternions in x, y, z, w memory order (Warp's) mapping body frame to world.

Layout of the files written for ``path = run.usd``::

    run.usd                       root layer: prototypes, static meshes, water,
                                  instancer with static protoIndices and the
                                  value-clip metadata (``Usd.ClipsAPI``)
    run_clips/manifest.usda       attributes that the clips provide
    run_clips/chunk_00000.usdc    time samples of ``frames_per_chunk`` frames
    run_clips/chunk_00001.usdc    ...

Only the chunk being filled lives in memory (about ``frames_per_chunk * N * 32``
bytes with colours, 20 without); it is saved to a temporary file and renamed
when full, after which the root layer is re-saved the same way, so a crash
leaves every finished chunk readable from the root stage. protoIndices is
constant per run, so it is authored once (no time samples).

Precision: USD stores ``positions`` as float32; nothing is subtracted, so the
rounding step is the float32 spacing of the coordinate (7.6e-6 m at 100 m,
6.1e-5 m at 1 km), fine for viewing. ``orientations`` is quath (float16
components, spacing 4.9e-4 near 1), i.e. an attitude error of order 1e-3 rad.
"""

import os

import numpy as np
from pxr import Gf, Sdf, Tf, Usd, UsdGeom, Vt

WORLD = "/World"
INSTANCER = "/World/Ice"

# Instancer attributes that live in the clip layers (time-sampled).
_CLIP_ATTRS = {
    "positions": Sdf.ValueTypeNames.Point3fArray,
    "orientations": Sdf.ValueTypeNames.QuathArray,
    "extent": Sdf.ValueTypeNames.Float3Array,
    "primvars:displayColor": Sdf.ValueTypeNames.Color3fArray,
    "invisibleIds": Sdf.ValueTypeNames.Int64Array,
}


def _export_atomic(layer, path):
    """Save ``layer`` to ``path`` through a temporary file in the same folder."""
    stem, ext = os.path.splitext(path)
    tmp = f"{stem}.tmp{ext}"
    if not layer.Export(tmp):
        raise OSError(f"USD could not write {tmp}")
    os.replace(tmp, path)


def _define_mesh(stage, prim_path, vertices, triangles, color=None):
    """Triangle mesh prim; ``vertices`` (V,3) [m] in the prim's frame."""
    vertices = np.ascontiguousarray(vertices, dtype=np.float32)
    triangles = np.ascontiguousarray(triangles, dtype=np.int32)
    mesh = UsdGeom.Mesh.Define(stage, prim_path)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(vertices))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(triangles), 3, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(triangles.ravel()))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([vertices.min(0), vertices.max(0)])))
    if color is not None:
        mesh.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, color))]))
    return mesh


class UsdTimelineWriter:
    """Writes body poses per output frame into a chunked USD timeline.

    ``prototypes``: list of ``(name, vertices (V,3) [m], triangles (T,3))``
    meshes in the BODY frame; ``proto_index``: (N,) prototype of each body;
    ``fps``: time codes per simulated second (``timeCodesPerSecond`` =
    ``framesPerSecond`` = fps); a frame at simulated time t [s] has time code
    t * fps (snapped to the nearest integer within 1e-6).
    """

    def __init__(self, path, prototypes, proto_index, fps, start_time=0.0,
                 frames_per_chunk=100, title=None):
        if frames_per_chunk < 1:
            raise ValueError("frames_per_chunk must be >= 1")
        self.path = os.fspath(path)
        self.fps = float(fps)
        self.frames_per_chunk = int(frames_per_chunk)
        self.proto_index = np.ascontiguousarray(proto_index, dtype=np.int32)
        self.n_bodies = len(self.proto_index)
        if self.n_bodies and not 0 <= self.proto_index.min() <= self.proto_index.max() < len(prototypes):
            raise ValueError("proto_index out of range of prototypes")

        stem = os.path.splitext(os.path.basename(self.path))[0]
        self._clip_dir_rel = f"{stem}_clips"
        self._clip_dir = os.path.join(os.path.dirname(os.path.abspath(self.path)), self._clip_dir_rel)
        os.makedirs(self._clip_dir, exist_ok=True)

        self._stage = Usd.Stage.CreateInMemory()
        self._stage.SetTimeCodesPerSecond(self.fps)
        self._stage.SetFramesPerSecond(self.fps)
        self._start_tc = self._time_code(start_time)
        self._stage.SetStartTimeCode(self._start_tc)
        self._stage.SetEndTimeCode(self._start_tc)
        UsdGeom.SetStageUpAxis(self._stage, UsdGeom.Tokens.z)
        UsdGeom.SetStageMetersPerUnit(self._stage, 1.0)
        world = UsdGeom.Xform.Define(self._stage, WORLD)
        self._stage.SetDefaultPrim(world.GetPrim())
        if title:
            self._stage.GetRootLayer().documentation = str(title)

        self._instancer = UsdGeom.PointInstancer.Define(self._stage, INSTANCER)
        UsdGeom.Scope.Define(self._stage, INSTANCER + "/Prototypes")
        radius = 0.0
        targets = []
        for name, vertices, triangles in prototypes:
            mesh = _define_mesh(self._stage, f"{INSTANCER}/Prototypes/{Tf.MakeValidIdentifier(name)}",
                                vertices, triangles)
            targets.append(mesh.GetPath())
            radius = max(radius, float(np.linalg.norm(np.asarray(vertices, float), axis=1).max()))
        self._proto_radius = radius
        self._instancer.CreatePrototypesRel().SetTargets(targets)
        self._instancer.CreateProtoIndicesAttr(Vt.IntArray.FromNumpy(self.proto_index))
        self._instancer.CreatePositionsAttr()
        self._instancer.CreateOrientationsAttr()
        self._instancer.CreateExtentAttr()

        manifest = Sdf.Layer.CreateAnonymous()
        spec = Sdf.CreatePrimInLayer(manifest, INSTANCER)
        for attr_name, type_name in _CLIP_ATTRS.items():
            Sdf.AttributeSpec(spec, attr_name, type_name)
        _export_atomic(manifest, os.path.join(self._clip_dir, "manifest.usda"))
        clips = Usd.ClipsAPI(self._instancer.GetPrim())
        clips.SetClipPrimPath(INSTANCER)
        clips.SetClipManifestAssetPath(Sdf.AssetPath(f"./{self._clip_dir_rel}/manifest.usda"))
        self._clip_paths = []
        self._clip_active = []

        self._chunk = None          # Sdf.Layer being filled
        self._chunk_frames = 0
        self._last_tc = None
        self._last_colors = None    # Vt arrays held across chunk boundaries
        self._color_tc = None       # time code of the last colour sample
        self._last_invisible = None
        self._closed = False

    def _time_code(self, time):
        tc = float(time) * self.fps
        return float(round(tc)) if abs(tc - round(tc)) < 1e-6 else tc

    def add_static_mesh(self, name, vertices, triangles, color=(0.6, 0.6, 0.6),
                        position=None, orientation_xyzw=None):
        """Static triangle mesh (e.g. the structure); ``vertices`` (V,3) [m] in
        its own frame, placed at ``position`` [m] with ``orientation_xyzw``."""
        UsdGeom.Xform.Define(self._stage, f"{WORLD}/Structure")
        mesh = _define_mesh(self._stage, f"{WORLD}/Structure/{Tf.MakeValidIdentifier(name)}",
                            vertices, triangles, color)
        if position is not None:
            mesh.AddTranslateOp().Set(Gf.Vec3d(*map(float, position)))
        if orientation_xyzw is not None:
            x, y, z, w = map(float, orientation_xyzw)
            mesh.AddOrientOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Quatd(w, x, y, z))
        return mesh.GetPath()

    def add_water_plane(self, center_xy, size_xy, z=0.0, color=(0.1, 0.3, 0.6), opacity=0.5):
        """Rectangle at height ``z`` [m] centred on ``center_xy`` [m], ``size_xy`` [m]."""
        cx, cy = map(float, center_xy)
        hx, hy = 0.5 * float(size_xy[0]), 0.5 * float(size_xy[1])
        vertices = [[cx - hx, cy - hy, z], [cx + hx, cy - hy, z],
                    [cx + hx, cy + hy, z], [cx - hx, cy + hy, z]]
        mesh = _define_mesh(self._stage, f"{WORLD}/Water", vertices, [[0, 1, 2], [0, 2, 3]], color)
        mesh.CreateDisplayOpacityAttr(Vt.FloatArray([float(opacity)]))
        return mesh.GetPath()

    def write_frame(self, time, positions, orientations_xyzw, colors=None, visible=None):
        """Add a frame at simulated time ``time`` [s].

        ``positions`` (N,3) [m] world; ``orientations_xyzw`` (N,4) body->world;
        ``colors`` (N,3) in [0,1] per body; ``visible`` (N,) bool. Colours and
        visibility left out keep their last written value (before the first
        one, USD's hold rules apply: undefined for the viewer to choose).
        """
        if self._closed:
            raise RuntimeError("writer is closed")
        tc = self._time_code(time)
        if self._last_tc is not None and tc <= self._last_tc:
            raise ValueError(f"time code {tc} not after previous {self._last_tc}")
        n = self.n_bodies
        pos = np.ascontiguousarray(positions, dtype=np.float32).reshape(n, 3)
        quat = np.ascontiguousarray(orientations_xyzw, dtype=np.float16).reshape(n, 4)
        if self._chunk is None:
            self._chunk = Sdf.Layer.CreateAnonymous()
            self._chunk_spec = Sdf.CreatePrimInLayer(self._chunk, INSTANCER)
            self._chunk_attrs = {}
            self._chunk_start_tc = tc
        # GfQuath keeps (imaginary, real) in memory, i.e. x, y, z, w like Warp.
        self._sample("positions", tc, Vt.Vec3fArray.FromNumpy(pos))
        self._sample("orientations", tc, Vt.QuathArray.FromNumpy(quat))
        if n:
            # conservative box; per-column reductions are ~10x faster than axis=0 on (N,3)
            r = self._proto_radius
            box = np.array([[pos[:, i].min() - r for i in range(3)], [pos[:, i].max() + r for i in range(3)]],
                           dtype=np.float32)
            self._sample("extent", tc, Vt.Vec3fArray.FromNumpy(box))
        if colors is not None:
            if self._last_colors is None:
                UsdGeom.PrimvarsAPI(self._instancer).CreatePrimvar(
                    "displayColor", Sdf.ValueTypeNames.Color3fArray, UsdGeom.Tokens.vertex)
            elif self._chunk_frames and self._color_tc != self._last_tc:
                # End the held run at the previous frame, else USD blends the
                # old and new colours linearly over all frames in between.
                self._sample("primvars:displayColor", self._last_tc, self._last_colors)
            self._last_colors = Vt.Vec3fArray.FromNumpy(
                np.ascontiguousarray(colors, dtype=np.float32).reshape(n, 3))
        if colors is not None or (self._chunk_frames == 0 and self._last_colors is not None):
            self._sample("primvars:displayColor", tc, self._last_colors)
            self._color_tc = tc
        if visible is not None:
            if self._last_invisible is None:
                self._instancer.CreateInvisibleIdsAttr()
            hidden = np.flatnonzero(~np.asarray(visible, dtype=bool).reshape(n)).astype(np.int64)
            self._last_invisible = Vt.Int64Array.FromNumpy(hidden)
        if visible is not None or (self._chunk_frames == 0 and self._last_invisible is not None):
            self._sample("invisibleIds", tc, self._last_invisible)
        self._last_tc = tc
        self._chunk_frames += 1
        if self._chunk_frames == self.frames_per_chunk:
            self._finish_chunk()

    def _sample(self, attr_name, tc, value):
        attr = self._chunk_attrs.get(attr_name)
        if attr is None:
            attr = Sdf.AttributeSpec(self._chunk_spec, attr_name, _CLIP_ATTRS[attr_name])
            self._chunk_attrs[attr_name] = attr
        self._chunk.SetTimeSample(attr.path, tc, value)

    def _finish_chunk(self):
        """Save the chunk being filled, release it and re-save the root layer."""
        k = len(self._clip_paths)
        name = f"chunk_{k:05d}.usdc"
        _export_atomic(self._chunk, os.path.join(self._clip_dir, name))
        self._chunk = self._chunk_spec = self._chunk_attrs = None
        self._chunk_frames = 0
        self._clip_paths.append(Sdf.AssetPath(f"./{self._clip_dir_rel}/{name}"))
        self._clip_active.append((self._chunk_start_tc, float(k)))
        clips = Usd.ClipsAPI(self._instancer.GetPrim())
        clips.SetClipAssetPaths(self._clip_paths)
        clips.SetClipActive(self._clip_active)
        self._stage.SetEndTimeCode(self._last_tc)
        self._save_root()

    def _save_root(self):
        _export_atomic(self._stage.GetRootLayer(), self.path)

    def close(self):
        """Save the last (partial) chunk and the root layer with its time range."""
        if self._closed:
            return
        if self._chunk is not None:
            self._finish_chunk()
        else:
            self._save_root()
        self._closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
