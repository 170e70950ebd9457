"""In-graph timeline of the settled pile's captured steps: when each kernel starts and ends within
its step, from CUPTI's kernel records (through torch.profiler, which the GPU machine has; Warp is
not instrumented, CUPTI sees every kernel of the process, graph nodes included).

    python benchmarks/step_timeline.py --bodies 1e4 --blocks 6 --json timeline.json
    python benchmarks/step_timeline.py --bodies 1e4 --filter-precision float32

A step is the span from one begin_step kernel to the next. Per kernel name (Warp's hash suffix
dropped): the median over steps of its start and end after the step's begin_step [µs], and how
many steps held it; then the median step period. Steps that hold a listing or a rebuild are
counted apart (their kernels are listed with the step that held them). CUDA only.
"""
from __future__ import annotations

import argparse
import json
import platform
import re
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np
import warp as wp

from bench_pour import build
from pile_tile import REFERENCE_SPEED
from dpdem_warp.simulator import Simulator

STEP_MARK = "begin_step"


def kernel_records(trace: dict) -> list[tuple[str, float, float]]:
    """(name without Warp's hash suffix, start, end) [µs] of the trace's kernels, by start."""
    out = []
    for ev in trace.get("traceEvents", []):
        if ev.get("cat") == "kernel" and "ts" in ev:
            name = re.sub(r"_[0-9a-f]{8}$", "", ev["name"].replace("_cuda_kernel_forward", ""))
            out.append((name, float(ev["ts"]), float(ev["ts"]) + float(ev.get("dur", 0.0))))
    return sorted(out, key=lambda r: r[1])


def steps_of(records: list[tuple[str, float, float]]) -> list[tuple[list, float | None]]:
    """The records cut at each begin_step (kernels before the first one dropped), each step with
    its period (to the next begin_step; None for the last) [µs]."""
    steps: list[list[tuple[str, float, float]]] = []
    for r in records:
        if STEP_MARK in r[0]:
            steps.append([])
        if steps:
            steps[-1].append(r)
    periods = [b[0][1] - a[0][1] for a, b in zip(steps, steps[1:])] + [None]
    return list(zip(steps, periods))


def summarise(steps: list[tuple[list, float | None]], usual: set[str]) -> dict:
    """Per kernel: median start and end after the step's begin_step [µs]; median period [µs]."""
    starts, ends = defaultdict(list), defaultdict(list)
    periods = [p for _, p in steps if p is not None]
    for s, _ in steps:
        t0 = s[0][1]
        for name, a, b in s:
            starts[name].append(a - t0)
            ends[name].append(b - t0)
    rows = {k: dict(start_us=float(np.median(starts[k])), end_us=float(np.median(ends[k])),
                    duration_us=float(np.median(np.subtract(ends[k], starts[k]))), steps=len(starts[k]))
            for k in sorted(starts, key=lambda k: np.median(starts[k]))}
    return dict(steps=len(steps), period_median_us=float(np.median(periods)) if periods else None,
                kernels={k: v for k, v in rows.items() if k in usual})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bodies", type=float, default=1e4)
    ap.add_argument("--block", type=int, default=50, help="steps per captured graph")
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--blocks", type=int, default=6, help="captured blocks recorded")
    ap.add_argument("--filter-precision", default=None, choices=["float64", "float32"])
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    import torch  # on the GPU machine; only for its CUPTI profiler
    from torch.profiler import ProfilerActivity, profile

    model, state = build(int(args.bodies), args.device)
    options = {} if args.filter_precision is None else dict(filter_precision=args.filter_precision)
    sim = Simulator(model, state, reference_speed=REFERENCE_SPEED, block_steps=args.block, **options)
    sim.run(args.warmup)
    torch.cuda.init()
    wp.synchronize_device(args.device)
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        for _ in range(args.blocks):
            sim._run_block()
        wp.synchronize_device(args.device)
    sim.check()
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "trace.json"
        prof.export_chrome_trace(str(path))
        trace = json.loads(path.read_text())
    steps = steps_of(kernel_records(trace))
    # a kernel in most steps is the lean step's own; the rest (listing, rebuild, block ends) apart
    count = defaultdict(int)
    for s, _ in steps:
        for name in {r[0] for r in s}:
            count[name] += 1
    usual = {k for k, v in count.items() if v >= 0.5 * len(steps)}
    plain = [(s, p) for s, p in steps if {r[0] for r in s} <= usual]
    out = dict(device=wp.get_device(args.device).name, warp=wp.config.version, host=platform.node(),
               bodies=model.n_bodies, block=args.block, warmup=args.warmup, blocks=args.blocks,
               filter_precision=args.filter_precision or "default", dt=sim.dt,
               lean=summarise(plain, usual), all=summarise(steps, set(count)),
               other_kernels={k: v for k, v in count.items() if k not in usual})
    print(f"{out['device']}  {model.n_bodies} bodies, {len(steps)} steps recorded, {len(plain)} with the usual kernels only")
    print(f"{'kernel':34s} {'start':>8s} {'end':>8s} {'dur':>8s}  steps   (µs after begin_step, medians)")
    for k, v in out["lean"]["kernels"].items():
        print(f"{k[:34]:34s} {v['start_us']:8.1f} {v['end_us']:8.1f} {v['duration_us']:8.1f}  {v['steps']}")
    print(f"step period, usual steps: {out['lean']['period_median_us']:.1f} µs; all steps: {out['all']['period_median_us']:.1f} µs")
    if out["other_kernels"]:
        print("other kernels (steps holding them):", ", ".join(f"{k} {v}" for k, v in out["other_kernels"].items()))
    if args.json:
        tmp = args.json.with_suffix(".tmp")
        tmp.write_text(json.dumps(out, indent=1))
        tmp.replace(args.json)


if __name__ == "__main__":
    main()
