"""Timing ablations: copies of a staged package tree with one piece of a per-step kernel taken out
or changed, or the step's kernels launched side by side, to time on the GPU what that costs (benchmarks/revisions.py, step_timeline.py).
They are not models: most of them change the physics, and none is for use.

    python benchmarks/revisions.py stage worktree                # the base, in .gpu/pk/worktree
    python benchmarks/ablations.py --base worktree pn pp fa ni    # .gpu/pk/pn, ... from it
    python benchmarks/ablations.py --list

Each ablation is a list of exact text replacements in the base's files; a replacement that no
longer matches the code (the code moved on) stops the staging with the file and the text named.
"""
from __future__ import annotations

import argparse
import shutil

from revisions import STAGE

CANDIDATES = "dpdem_warp/kernels/contact_candidates.py"
CONTACT = "dpdem_warp/kernels/contact.py"
HANDOVER = "dpdem_warp/kernels/handover.py"
COLLISION = "dpdem_warp/collision.py"
_PREVIOUS = "hist_out.e_prev[q] = previous_edge_entry_at(hist_in, work.cross_entry[j], slot, k)"
_ALLOWED = "allowed = eh.valid != 0 and planes_allow(geom, it, eh)"
_PUSH = "hist_out.e_next[q] = wp.atomic_exch(hist_out.e_head, slot, taken)"


def _lag(edge_waits_for_screen: bool, vertex_lags: bool) -> list:
    """The edits of the lag ablations in CollisionPipeline (collision.py): force kernels launched with
    last step's side (h_in) as the side they evaluate, on streams of their own."""
    streams = "        self.edge_stream = wp.Stream(dev) if self.vertex_stream is not None else None  # ablation lag\n"
    forks, joins = "            self.edge_stream.wait_stream(main)\n", "            main.wait_stream(self.edge_stream)\n"
    if vertex_lags:
        streams += "        self.vf_stream = wp.Stream(dev) if self.vertex_stream is not None else None\n"
        forks += "            self.vf_stream.wait_stream(main)\n"
        joins += "            main.wait_stream(self.vf_stream)\n"
    lagged = "[geom, bodies, law, self.pairs, h_in, h_in, halt]"
    vertex = ("            launch(vertex_contact_forces, h_out.v_cap, forces)\n" if not vertex_lags else
              "        with self._on(self.vf_stream):  # ablation lag3\n"
              f"            launch(vertex_contact_forces, h_out.v_cap, {lagged})\n")
    wait = "            if side is not None:\n                self.edge_stream.wait_event(self.screened)\n"
    edge = ("        with self._on(self.edge_stream):  # ablation lag\n" + (wait if edge_waits_for_screen else "")
            + f"            launch(edge_contact_forces, h_out.slot.shape[0] - h_out.v_cap, {lagged})\n")
    return [(COLLISION, "        self.screened = wp.Event(dev) if self.vertex_stream is not None else None\n",
             "        self.screened = wp.Event(dev) if self.vertex_stream is not None else None\n" + streams),
            (COLLISION, "            side.wait_stream(main)  # both",
             forks + "            side.wait_stream(main)  # both"),
            (COLLISION, "            launch(vertex_contact_forces, h_out.v_cap, forces)\n        if gate.lists:",
             vertex + "        if gate.lists:"),
            (COLLISION, "        if side is not None:\n            main.wait_event(self.screened)\n"
                        "        launch(edge_contact_forces, h_out.slot.shape[0] - h_out.v_cap, forces)\n"
                        "        if side is not None:\n            main.wait_stream(side)\n",
             edge + "        if side is not None:\n            main.wait_stream(side)\n" + joins)]


def _register_caps(vertex, edge) -> list:
    """The force kernels (contact.entry_force_kernel) compiled with these register caps (None: none),
    so that more of their threads are resident beside the step's other kernels."""
    return [(CONTACT, '    @wp.kernel(name="vertex_contact_forces" if vertex else "edge_contact_forces")',
             f'    @wp.kernel(cuda_max_registers={vertex} if vertex else {edge}, '
             'name="vertex_contact_forces" if vertex else "edge_contact_forces")')]


ABLATIONS = {
    "pn": ("planes pass: no lookup of last step's entry (no edge springs carried)",
           [(CANDIDATES, _PREVIOUS, "hist_out.e_prev[q] = -1")]),
    "pp": ("planes pass: no plane tests (every interior crossing pair is listed: about 3x the entries)",
           [(CANDIDATES, _ALLOWED, "allowed = eh.valid != 0")]),
    "pm": ("planes pass: no plane tests, no lookup, no push on the pair's list",
           [(CANDIDATES, _PREVIOUS, "hist_out.e_prev[q] = -1"), (CANDIDATES, _ALLOWED, "allowed = eh.valid != 0"),
            (CANDIDATES, _PUSH, "hist_out.e_next[q] = -1")]),
    "pz": ("planes pass: each crossing pair's item read, then refused (no pose, no tests, no queue): the "
           "pass's floor (refused on a test of the slot, so its load stays); the edge forces get no entries",
           [(CANDIDATES, "            ea = work.edge[i]\n            p = pair_pose(bodies, pairs, slot)\n",
             "            ea = work.edge[i]\n            if slot >= 0:\n                work.cross_entry[j] = -1\n"
             "                j += workers\n                continue\n            p = pair_pose(bodies, pairs, slot)\n")]),
    "lag": ("edge forces beside the planes pass, on a stream of their own after the screen: they evaluate last "
            "step's edge family (the side the step reads) while the planes pass lists this step's; the chain a "
            "filter run one step ahead would leave (springs, stiffness sums and hints are not kept right)",
            _lag(edge_waits_for_screen=True, vertex_lags=False)),
    "lag2": ("lag, and the edge forces do not wait for the screen either", _lag(False, False)),
    "lag3": ("lag2, and the vertex forces evaluate last step's screened entries beside the screen, on a stream "
             "of their own: the four per-step contact kernels side by side", _lag(False, True)),
    "vr128": ("vertex force kernel capped at 128 registers (164 uncapped; 140 B of spill stores)", _register_caps(128, None)),
    "er168": ("edge force kernel capped at 168 registers (238 uncapped; 504 B of spill stores)", _register_caps(None, 168)),
    "er128": ("edge force kernel capped at 128 registers (1,000 B of spill stores)", _register_caps(None, 128)),
    "fr128": ("both force kernels capped at 128 registers", _register_caps(128, 128)),
    "fa": ("force kernels: one atomic per thread and component, no warp sums (accumulate.add_wrench)",
           [(CONTACT, "add_wrench(bodies.f, bodies.t, p.b, f - phi * g.dw_xb, wp.cross(rb, f) - phi * g.dw_tb)",
             "wp.atomic_add(bodies.f, p.b, f - phi * g.dw_xb)\n"
             "    wp.atomic_add(bodies.t, p.b, wp.cross(rb, f) - phi * g.dw_tb)"),
            (CONTACT, "add_wrench(bodies.f, bodies.t, p.a, -f - phi * g.dw_xa, -wp.cross(ra, f) - phi * g.dw_ta)",
             "wp.atomic_add(bodies.f, p.a, -f - phi * g.dw_xa)\n"
             "    wp.atomic_add(bodies.t, p.a, -wp.cross(ra, f) - phi * g.dw_ta)"),
            (CONTACT, "add_scalar(hist_out.stiff, slot, hertz_stiffness(law, mp, g))",
             "wp.atomic_add(hist_out.stiff, slot, hertz_stiffness(law, mp, g))")]),
    "ni": ("edge force kernel: the end margin compiled once and called four times (noinline), not inlined "
           "four times: 456 SASS instructions fewer, 5,664 to 5,208 (the same CPU state)",
           [(HANDOVER, "@wp.func\ndef end_margin_gradient(", "@wp.func(inline=False)\ndef end_margin_gradient(")]),
}


def stage(base: str, names: list[str]) -> None:
    """.gpu/pk/<name> = .gpu/pk/<base> with the ablation's replacements."""
    src = STAGE / base
    if not (src / "dpdem_warp").is_dir():
        raise SystemExit(f"no staged tree {src} (revisions.py stage {base})")
    for name in names:
        _, edits = ABLATIONS[name]
        dst = STAGE / name
        shutil.rmtree(dst, ignore_errors=True)
        shutil.copytree(src, dst)
        for rel, old, new in edits:
            path = dst / rel
            text = path.read_text()
            if text.count(old) != 1:
                shutil.rmtree(dst)
                raise SystemExit(f"ablation {name}: {rel} holds {text.count(old)} copies of {old!r}, not one")
            path.write_text(text.replace(old, new))
        print(f"staged {name} (from {base}) in {dst}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", default="worktree", help="the staged tree the ablations start from (.gpu/pk/BASE)")
    ap.add_argument("--list", action="store_true", help="name and describe the ablations")
    ap.add_argument("names", nargs="*", metavar="NAME", help=f"of {', '.join(ABLATIONS)}")
    args = ap.parse_args()
    unknown = [n for n in args.names if n not in ABLATIONS]
    if unknown:
        ap.error(f"no ablation {unknown}; --list names them")
    if args.list or not args.names:
        for name, (doc, _) in ABLATIONS.items():
            print(f"{name:4s} {doc}")
        return
    stage(args.base, args.names)


if __name__ == "__main__":
    main()
