"""The scene-file schema: every key, its type, default, unit and allowed range.

One table drives validation (unknown keys and out-of-range values fail naming key and line) and
the scene reference in the README (``python -m dpdem_warp.scene_schema`` prints it as Markdown).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Key:
    type: type | tuple
    default: Any  # REQUIRED for keys that must be given
    unit: str
    allowed: str  # human-readable range, shown in errors
    doc: str
    check: Any = None  # callable(value) -> bool


REQUIRED = object()
pos = lambda v: v > 0  # noqa: E731
nonneg = lambda v: v >= 0  # noqa: E731
vec3 = lambda v: len(v) == 3  # noqa: E731

SCHEMA: dict[str, dict[str, Key]] = {
    "scene": {
        "name": Key(str, REQUIRED, "", "text", "scene name, used in output file names"),
        "description": Key(str, "", "", "text", "free text"),
    },
    "simulation": {
        "duration": Key((int, float), 1.0, "s", "> 0", "simulated time", pos),
        "dt": Key((int, float), None, "s", "> 0 and <= the stable limit", "time step; default dt_factor × stable limit"),
        "dt_factor": Key((int, float), 0.1, "", "(0, 1]", "default step as a fraction of the stable limit",
                         lambda v: 0 < v <= 1),
        "gravity": Key(list, [0.0, 0.0, -9.81], "m/s^2", "3 numbers", "gravity vector (z up)", vec3),
        "reference_speed": Key((int, float), None, "m/s", "> 0", "largest expected impact speed (stable step)", pos),
        "calibration_speed": Key((int, float), None, "m/s", "> 0",
                                 "speed at which the restitution is exact (default reference_speed)", pos),
        "output_interval": Key((int, float), 0.05, "s", "> 0", "time between output frames", pos),
        "seed": Key(int, 0, "", "integer", "random seed of generators"),
    },
    "contact": {
        "skin": Key((int, float), None, "m", ">= 0", "pair-list margin (default 0.2 × largest element radius)", nonneg),
        "rebuild_interval": Key(int, 100, "steps", ">= 1", "steps between pair-list rebuilds at most (sooner when "
                                "a body moved half the skin)", lambda v: v >= 1),
        "list_margin": Key((int, float), None, "m", ">= 0", "least sub-contact list margin of a body: the list is "
                           "kept until a point moved half its body's margin (default 0.1 × smallest dilation "
                           "radius)", nonneg),
        "list_margin_max": Key((int, float), None, "m", ">= list_margin", "most list margin of a body (default "
                               "the larger of list_margin and skin/4)", nonneg),
        "list_steps": Key(int, 130, "steps", ">= 0", "a body's list margin lasts this many steps at its speed "
                          "when the list is made, within [list_margin, list_margin_max]", lambda v: v >= 0),
        "max_pairs_per_body": Key(int, 48, "", ">= 1", "pair slots per body", lambda v: v >= 1),
        "vertex_candidates_per_body": Key(int, 32, "", ">= 1", "vertex sub-contact list entries per body (they "
                                          "hold the tangential history)", lambda v: v >= 1),
        "edge_candidates_per_body": Key(int, 32, "", ">= 1", "edge-pair sub-contact list entries per body; also "
                                        "the items per body of the edge-pair work list (one per touching "
                                        "pair and candidate edge of its first body) and of its queue of "
                                        "crossing edge pairs",
                                        lambda v: v >= 1),
        "filter_precision": Key(str, "float64", "", "float64 or float32", "arithmetic of the per-step filters' "
                                "plane tests (the planes pass, the vertex screen); float32 lets through every "
                                "sub-contact float64 does and a few more, evaluated in float64: the same state",
                                lambda v: v in ("float64", "float32")),
    },
    "materials": {
        "name": Key(str, REQUIRED, "", "text", "material name"),
        "density": Key((int, float), REQUIRED, "kg/m^3", "> 0", "density", pos),
        "young": Key((int, float), REQUIRED, "Pa", "> 0", "Young's modulus", pos),
        "poisson": Key((int, float), 0.3, "", "(-1, 0.5)", "Poisson's ratio", lambda v: -1 < v < 0.5),
        "friction": Key((int, float), 0.3, "", ">= 0", "Coulomb friction against itself", nonneg),
        "restitution": Key((int, float), 0.5, "", "(0, 1]", "normal restitution at the calibration speed",
                           lambda v: 0 < v <= 1),
    },
    "pairs": {
        "materials": Key(list, REQUIRED, "", "two material names", "the pair", lambda v: len(v) == 2),
        "friction": Key((int, float), None, "", ">= 0", "pair friction (default: smaller of the two)", nonneg),
        "restitution": Key((int, float), None, "", "(0, 1]", "pair restitution (default: smaller)",
                           lambda v: 0 < v <= 1),
    },
    "shapes": {
        "name": Key(str, REQUIRED, "", "text", "shape name"),
        "type": Key(str, REQUIRED, "", "box | prism | polygon | hull", "shape kind",
                    lambda v: v in ("box", "prism", "polygon", "hull")),
        "radius": Key((int, float), REQUIRED, "m", "0 <= r < inradius", "dilation radius", nonneg),
        "size": Key(list, None, "m", "3 numbers > 0", "box: outer edge lengths", vec3),
        "sides": Key(int, None, "", ">= 3", "prism: number of sides", lambda v: v >= 3),
        "circumradius": Key((int, float), None, "m", "> 0", "prism: outer circumradius", pos),
        "height": Key((int, float), None, "m", "> 0", "prism: height", pos),
        "polygon": Key(list, None, "m", "convex, >= 3 points [x, y]", "polygon: outline, extruded over height"),
        "points": Key(list, None, "m", ">= 4 points [x, y, z]", "hull: points whose convex hull is the shape"),
    },
    "bodies": {
        "shape": Key(str, REQUIRED, "", "a shape name", "shape"),
        "material": Key(str, REQUIRED, "", "a material name", "material"),
        "kind": Key(str, "dynamic", "", "dynamic | fixed | kinematic", "motion type",
                    lambda v: v in ("dynamic", "fixed", "kinematic")),
        "position": Key(list, [0.0, 0.0, 0.0], "m", "3 numbers", "where the shape's frame is placed", vec3),
        "orientation": Key(list, [0.0, 0.0, 0.0, 1.0], "", "unit quaternion x, y, z, w", "orientation",
                           lambda v: len(v) == 4),
        "velocity": Key(list, [0.0, 0.0, 0.0], "m/s", "3 numbers", "initial (or prescribed) velocity", vec3),
        "angular_velocity": Key(list, [0.0, 0.0, 0.0], "rad/s", "3 numbers", "initial (or prescribed)", vec3),
        "name": Key(str, None, "", "text", "body name (loads are reported per fixed/kinematic body name)"),
    },
    "container": {
        "inner_size": Key(list, REQUIRED, "m", "3 numbers > 0", "inner box size; floor top at z = 0", vec3),
        "wall_thickness": Key((int, float), 0.5, "m", "> 0", "wall thickness", pos),
        "radius": Key((int, float), 0.02, "m", ">= 0", "dilation radius of the walls", nonneg),
        "material": Key(str, REQUIRED, "", "a material name", "wall material"),
        "open_top": Key(bool, True, "", "true | false", "leave the lid off"),
    },
    "pour": {
        "count": Key(int, REQUIRED, "", ">= 1", "number of bodies", lambda v: v >= 1),
        "shapes": Key(list, REQUIRED, "", "shape names", "shapes drawn uniformly at random"),
        "material": Key(str, REQUIRED, "", "a material name", "material"),
        "spacing": Key((int, float), None, "m", "> 0", "lattice spacing (default 2.2 × largest radius)", pos),
        "base_height": Key((int, float), 0.2, "m", ">= 0", "gap between the floor and the lowest layer", nonneg),
        "speed": Key((int, float), 0.5, "m/s", ">= 0", "random initial speed scale", nonneg),
    },
    "output": {  # what `dpdem run` writes (dpdem_warp/runner.py); every key optional
        "usd": Key(bool, True, "", "true | false", "write the USD timeline (timeline.usd)"),
        "usd_interval": Key((int, float), None, "s", "> 0",
                            "time between USD frames (default simulation.output_interval)", pos),
        "frames_per_chunk": Key(int, 100, "", ">= 1", "USD frames per clip file", lambda v: v >= 1),
        "snapshot_interval": Key((int, float), None, "s", "> 0",
                                 "time between element snapshots in results.h5 (default output_interval)", pos),
        "series_interval": Key((int, float), None, "s", "> 0",
                               "time between energy / phase-series rows (default output_interval / 10)", pos),
        "load_every": Key(int, 1, "steps", ">= 1", "steps between structure-load rows", lambda v: v >= 1),
        "checkpoint_interval": Key((int, float), 600.0, "s (wall)", "> 0", "wall time between checkpoints", pos),
        "flush_interval": Key((int, float), 2.0, "s (wall)", ">= 0", "most wall time results stay unflushed",
                              nonneg),
        "xdmf": Key(bool, False, "", "true | false", "write results.xdmf (ParaView) at the end"),
    },
}

ARRAY_TABLES = ("materials", "pairs", "shapes", "bodies")


def markdown() -> str:
    """The scene reference as Markdown tables."""
    out = []
    for table, keys in SCHEMA.items():
        head = f"[[{table}]]" if table in ARRAY_TABLES else f"[{table}]"
        out += [f"#### `{head}`", "", "| key | unit | default | allowed | meaning |", "|---|---|---|---|---|"]
        for k, spec in keys.items():
            d = "required" if spec.default is REQUIRED else ("auto" if spec.default is None else repr(spec.default))
            out.append(f"| `{k}` | {spec.unit} | {d} | {spec.allowed} | {spec.doc} |")
        out.append("")
    return "\n".join(out)


if __name__ == "__main__":
    print(markdown())
