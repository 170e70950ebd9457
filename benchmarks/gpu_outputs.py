"""GPU check of the run outputs (issue 4): restart on CUDA, the runner inside CUDA graphs, the cost
of the outputs, and the 1e5-floe ship example. Prints a table last; JSON into $OUT if set.

    python benchmarks/gpu_outputs.py [--floes 100000] [--ship-steps 2000]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import warp as wp

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "examples"))


def bare_rate(sim, n: int, dev) -> float:
    """Steps/s of sim.run(n) alone, over the steps that ran (whole graph blocks on a GPU)."""
    wp.synchronize_device(dev)
    t0, s0 = time.perf_counter(), sim.steps_done
    sim.run(n)
    wp.synchronize_device(dev)
    return (sim.steps_done - s0) / (time.perf_counter() - t0)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--floes", type=int, default=100_000)
    ap.add_argument("--ship-steps", type=int, default=2000)
    ap.add_argument("--device", default="cuda:0")
    a = ap.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    dev = a.device
    from dpdem_warp.checkpoint import load_checkpoint, restore_checkpoint, save_checkpoint
    from dpdem_warp.io.results import open_results
    from dpdem_warp.runner import build_simulator, run_scene
    from dpdem_warp.scene import load_scene

    rows, out = [], {}
    tmp = Path(tempfile.mkdtemp())
    try:
        import pxr  # noqa: F401

        usd = True
    except ImportError:
        usd = False
    card = wp.get_device(dev).name
    out["card"], out["warp"] = card, wp.config.version

    # 1. restart on CUDA vs straight, and straight vs straight (atomics order)
    cfg = load_scene(ROOT / "tests" / "scenes" / "tiny.toml")

    def state(sim):
        return {k: a.numpy() for k, a in sim.checkpoint_arrays().items() if k.startswith("state/")}

    s1, _ = build_simulator(cfg, dev)
    s1.run(400)
    s2, _ = build_simulator(cfg, dev)
    s2.run(400)
    h, _ = build_simulator(cfg, dev)
    h.run(200)
    save_checkpoint(tmp / "ck.h5", h, {}, cfg.text)
    r, _ = build_simulator(cfg, dev)
    restore_checkpoint(r, load_checkpoint(tmp / "ck.h5"), cfg.text)
    r.run(200)
    a1, a2, ar = state(s1), state(s2), state(r)
    d_ss = max(float(np.abs(a1[k] - a2[k]).max()) for k in a1)
    d_sr = max(float(np.abs(a1[k] - ar[k]).max()) for k in a1)
    dx = float(np.abs(a1["state/x"] - ar["state/x"]).max())
    rows.append(("restart tiny 200+200 vs 400 (CUDA)", f"max |diff| all state {d_sr:.3g}, x {dx:.3g} m; "
                 f"straight vs straight {d_ss:.3g}"))
    out["restart"] = dict(restart_vs_straight=d_sr, x=dx, straight_vs_straight=d_ss)

    # 2. the runner inside CUDA graphs: cadences rounded to blocks, loads every step, resume
    run_dir = tmp / "tiny"
    s = run_scene(cfg, run_dir, device=dev, steps=400, progress=False, usd=usd)
    s2 = run_scene(cfg, run_dir, device=dev, steps=600, progress=False, resume=True, usd=usd)
    with open_results(run_dir / "results.h5") as res:
        load = res.get_series("loads/floor").data
        snaps = [st for st, _ in res.snapshots()]
        e = res.get_series("energy/budget").data
        ok = (len(load) == 600 and np.allclose(np.diff(load[:, 0]), 1e-4) and snaps == list(range(0, 601, 50))
              and res.metadata["status"] == "completed")
    rows.append(("runner on CUDA graph, tiny 400 + resume 600", f"ok={ok}: {len(load)} load rows, snapshots {snaps[:3]}.."
                 f"{snaps[-1]}, {len(e)} energy rows; {s.steps_per_s:.0f} / {s2.steps_per_s:.0f} steps/s"))
    out["runner_graph_ok"] = bool(ok)

    # 3. cost of the outputs on the pour scene: bare Simulator.run vs Runner with every output
    pour = load_scene(ROOT / "scenes" / "pour.toml")
    n = 5000
    sim, _ = build_simulator(pour, dev)
    sim.run(100)
    bare = bare_rate(sim, n, dev)
    t0 = time.perf_counter()
    sp = run_scene(pour, tmp / "pour", device=dev, steps=n, progress=False, usd=usd)
    total = n / (time.perf_counter() - t0)
    rows.append(("pour 300 bodies, 5000 steps", f"bare {bare:.0f} steps/s; with outputs {sp.steps_per_s:.0f} steps/s "
                 f"(loop), {total:.0f} steps/s incl. set-up and files"))
    out["pour"] = dict(bare=bare, runner=sp.steps_per_s, total=total)

    # 4. the ship example at scale
    import ship_in_broken_ice as ex

    t0 = time.perf_counter()
    scene = ex.build(a.floes)
    t_build = time.perf_counter() - t0
    t0 = time.perf_counter()
    sim = scene.simulator(device=dev, max_pairs_per_body=24)
    t_sim = time.perf_counter() - t0
    from dpdem_warp.api import run
    from dpdem_warp.runner import device_bytes

    mem = device_bytes(sim)
    t0 = time.perf_counter()
    runner = run(sim, out=tmp / "ship", scene=scene, steps=a.ship_steps, overwrite=True, usd=usd, progress=False,
                 output_interval=sim.dt * 500, series_interval=sim.dt * 100)
    t_run = time.perf_counter() - t0
    sm = runner.summary
    size = sum(f.stat().st_size for f in (tmp / "ship").rglob("*") if f.is_file())
    rows.append((f"ship example {scene.n_bodies} bodies", f"scene build {t_build:.1f} s, simulator {t_sim:.1f} s, "
                 f"dt {sim.dt:.3g} s, {sm.steps_per_s:.0f} steps/s = {sm.steps_per_s * scene.n_bodies:.3g} "
                 f"element-steps/s with outputs (usd={usd}); {a.ship_steps} steps in {t_run:.1f} s; "
                 f"device arrays {mem / 2**20:.0f} MiB; outputs {size / 2**20:.1f} MiB"))
    out["ship"] = dict(bodies=scene.n_bodies, build_s=t_build, sim_s=t_sim, dt=sim.dt, steps_per_s=sm.steps_per_s,
                       run_s=t_run, mem_bytes=mem, out_bytes=size, usd=usd, steps=a.ship_steps)
    # the same steps without the runner, for the overhead
    sim2 = scene.simulator(device=dev, max_pairs_per_body=24)
    sim2.run(100)
    bare = bare_rate(sim2, a.ship_steps, dev)
    rows.append(("ship example, bare Simulator.run", f"{bare:.0f} steps/s"))
    out["ship"]["bare_steps_per_s"] = bare

    shutil.rmtree(tmp, ignore_errors=True)
    if os.environ.get("OUT"):
        Path(os.environ["OUT"], "gpu_outputs.json").write_text(json.dumps(out, indent=1, default=float))
    print(f"\n{card}, Warp {wp.config.version}")
    for k, v in rows:
        print(f"{k:45s} {v}")


if __name__ == "__main__":
    main()
