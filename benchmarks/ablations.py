"""Timing ablations: copies of a staged package tree with one piece of a per-step kernel taken out
or changed, to time on the GPU what that piece costs (benchmarks/revisions.py, step_timeline.py).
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
from pathlib import Path

from revisions import STAGE

CANDIDATES = "dpdem_warp/kernels/contact_candidates.py"
CONTACT = "dpdem_warp/kernels/contact.py"
HANDOVER = "dpdem_warp/kernels/handover.py"
_PREVIOUS = "hist_out.e_prev[q] = previous_edge_entry_at(hist_in, work.cross_entry[j], slot, k)"
_ALLOWED = "allowed = eh.valid != 0 and planes_allow(geom, it, eh)"
_PUSH = "hist_out.e_next[q] = wp.atomic_exch(hist_out.e_head, slot, taken)"

ABLATIONS = {
    "pn": ("planes pass: no lookup of last step's entry (no edge springs carried)",
           [(CANDIDATES, _PREVIOUS, "hist_out.e_prev[q] = -1")]),
    "pp": ("planes pass: no plane tests (every interior crossing pair is listed: about 3x the entries)",
           [(CANDIDATES, _ALLOWED, "allowed = eh.valid != 0")]),
    "pm": ("planes pass: no plane tests, no lookup, no push on the pair's list",
           [(CANDIDATES, _PREVIOUS, "hist_out.e_prev[q] = -1"), (CANDIDATES, _ALLOWED, "allowed = eh.valid != 0"),
            (CANDIDATES, _PUSH, "hist_out.e_next[q] = -1")]),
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
