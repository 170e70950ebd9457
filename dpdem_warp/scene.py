"""Scene files (TOML): load, validate against scene_schema, and build a Model/State/Simulator.

Errors name the table, the key and its line in the file, and the allowed range, before any work.
"""
from __future__ import annotations

import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .scene_schema import ARRAY_TABLES, REQUIRED, SCHEMA

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


class SceneError(ValueError):
    """Invalid scene file; the message names the key and line."""


def _line_of(text: str, table: str, key: str | None, index: int = 0) -> int | None:
    """1-based line of `key` inside the index-th occurrence of [table]/[[table]] (None if absent)."""
    lines = text.splitlines()
    header = re.compile(r"^\s*\[\[?\s*" + re.escape(table) + r"\s*\]\]?\s*$")
    seen = -1
    for n, line in enumerate(lines):
        if header.match(line):
            seen += 1
            if seen == index:
                if key is None:
                    return n + 1
                for m in range(n + 1, len(lines)):
                    if re.match(r"^\s*\[", lines[m]):
                        break
                    if re.match(r"^\s*" + re.escape(key) + r"\s*=", lines[m]):
                        return m + 1
                return n + 1
    return None


def _validate_table(values: dict, table: str, text: str, source: str, index: int = 0) -> dict:
    spec = SCHEMA[table]
    where = f"[[{table}]] #{index + 1}" if table in ARRAY_TABLES else f"[{table}]"
    out = {}
    for key, val in values.items():
        if key not in spec:
            line = _line_of(text, table, key, index)
            raise SceneError(f"{source}:{line}: unknown key '{key}' in {where} (known: {', '.join(spec)})")
    for key, k in spec.items():
        if key not in values:
            if k.default is REQUIRED:
                raise SceneError(f"{source}:{_line_of(text, table, None, index)}: {where} needs '{key}' ({k.allowed})")
            out[key] = k.default
            continue
        val = values[key]
        line = _line_of(text, table, key, index)
        ok_type = isinstance(val, k.type) and not (isinstance(val, bool) and k.type in ((int, float), int))
        if not ok_type or (k.check is not None and not k.check(val)):
            unit = f" {k.unit}" if k.unit else ""
            raise SceneError(f"{source}:{line}: {where} {key}={val!r} is out of range: allowed {k.allowed}{unit}")
        out[key] = val
    return out


@dataclass
class SceneConfig:
    """A validated scene: plain dicts per table, plus the source text (stored with the results)."""

    tables: dict
    text: str
    path: str

    def __getitem__(self, table):
        return self.tables[table]


def load_scene(path: str | Path) -> SceneConfig:
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"scene file '{path}' not found")
    text = path.read_text()
    return parse_scene(text, str(path))


def parse_scene(text: str, source: str = "<scene>") -> SceneConfig:
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{source}: TOML syntax error: {e}") from None
    for table in raw:
        if table not in SCHEMA:
            raise SceneError(f"{source}:{_line_of(text, table, None)}: unknown table [{table}] "
                             f"(known: {', '.join(SCHEMA)})")
    tables = {}
    for table in SCHEMA:
        val = raw.get(table)
        if table in ARRAY_TABLES:
            if val is not None and not isinstance(val, list):
                raise SceneError(f"{source}:{_line_of(text, table, None)}: [{table}] must be an array [[{table}]]")
            tables[table] = [_validate_table(v, table, text, source, i) for i, v in enumerate(val or [])]
        elif val is not None or table in ("scene", "simulation", "contact"):
            if val is not None and not isinstance(val, dict):
                raise SceneError(f"{source}: [{table}] must be a table")
            tables[table] = _validate_table(val or {}, table, text, source)
    return SceneConfig(tables, text, source)


def make_shape(spec: dict):
    """A ConvexShape from a validated [[shapes]] entry."""
    from . import shapes

    kind, name, r = spec["type"], spec["name"], float(spec["radius"])
    need = {"box": ["size"], "prism": ["sides", "circumradius", "height"], "polygon": ["polygon", "height"],
            "hull": ["points"]}[kind]
    for key in need:
        if spec[key] is None:
            raise SceneError(f"shape '{name}' of type {kind} needs '{key}'")
    if kind == "box":
        return shapes.box(size=spec["size"], radius=r, name=name)
    if kind == "prism":
        return shapes.regular_prism(spec["sides"], spec["circumradius"], spec["height"], radius=r, name=name)
    if kind == "polygon":
        h = float(spec["height"])
        return shapes.extruded_polygon(np.asarray(spec["polygon"], float), -0.5 * h, 0.5 * h, radius=r, name=name)
    return shapes.convex_hull(np.asarray(spec["points"], float), radius=r, name=name)


def build_scene(cfg: SceneConfig, device: str = "cpu"):
    """(model, state, simulator kwargs) of a validated scene."""
    from . import shapes as shp
    from .builder import ModelBuilder
    from .materials import Material

    sim = cfg["simulation"]
    b = ModelBuilder(gravity=sim["gravity"])
    mats = {}
    for m in cfg["materials"]:
        mats[m["name"]] = b.add_material(Material(**m))

    def material(name, where):
        if name not in mats:
            raise SceneError(f"{where}: unknown material '{name}' (known: {sorted(mats)})")
        return mats[name]

    for p in cfg["pairs"]:
        a, c = (material(n, "[[pairs]]") for n in p["materials"])
        b.materials.set_pair(a, c, p["friction"], p["restitution"])
    shape_of = {s["name"]: make_shape(s) for s in cfg["shapes"]}

    def shape(name, where):
        if name not in shape_of:
            raise SceneError(f"{where}: unknown shape '{name}' (known: {sorted(shape_of)})")
        return shape_of[name]

    if "container" in cfg.tables:
        c = cfg["container"]
        lx, ly, lz = c["inner_size"]
        t = c["wall_thickness"]
        mat = material(c["material"], "[container]")
        walls = [((lx + 2 * t, ly + 2 * t, t), (0, 0, -0.5 * t), "floor"),
                 ((t, ly + 2 * t, lz), (-0.5 * (lx + t), 0, 0.5 * lz), "wall_x0"),
                 ((t, ly + 2 * t, lz), (0.5 * (lx + t), 0, 0.5 * lz), "wall_x1"),
                 ((lx, t, lz), (0, -0.5 * (ly + t), 0.5 * lz), "wall_y0"),
                 ((lx, t, lz), (0, 0.5 * (ly + t), 0.5 * lz), "wall_y1")]
        if not c["open_top"]:
            walls.append(((lx + 2 * t, ly + 2 * t, t), (0, 0, lz + 0.5 * t), "lid"))
        for size, at, name in walls:
            b.add_body(shp.box(size=size, radius=c["radius"], name=name), mat, position=at, kind="fixed", name=name)
    for k, body in enumerate(cfg["bodies"]):
        b.add_body(shape(body["shape"], f"[[bodies]] #{k + 1}"), material(body["material"], f"[[bodies]] #{k + 1}"),
                   position=body["position"], orientation=body["orientation"], velocity=body["velocity"],
                   angular_velocity=body["angular_velocity"], kind=body["kind"], name=body["name"])
    if "pour" in cfg.tables:
        from .generators import pour

        p = cfg["pour"]
        if "container" not in cfg.tables:
            raise SceneError("[pour] needs a [container] to pour into")
        pour(b, [shape(s, "[pour]") for s in p["shapes"]], material(p["material"], "[pour]"), p["count"],
             cfg["container"]["inner_size"], spacing=p["spacing"], base_height=p["base_height"],
             speed=p["speed"], seed=sim["seed"])
    model, state = b.finalize(device)
    con = cfg["contact"]
    kwargs = dict(dt=sim["dt"], dt_factor=sim["dt_factor"], reference_speed=sim["reference_speed"],
                  calibration_speed=sim["calibration_speed"], skin=con["skin"],
                  rebuild_interval=con["rebuild_interval"], list_margin=con["list_margin"],
                  list_margin_max=con["list_margin_max"], list_steps=con["list_steps"],
                  max_pairs_per_body=con["max_pairs_per_body"],
                  vertex_candidates_per_body=con["vertex_candidates_per_body"],
                  edge_candidates_per_body=con["edge_candidates_per_body"],
                  filter_precision=con["filter_precision"])
    return model, state, kwargs
