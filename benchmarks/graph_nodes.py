"""What one node of a captured CUDA graph costs on the critical path (benchmark, CUDA only).

A step of the pour is a chain of small nodes: kernels, memsets and conditional nodes (the
captured-block gate, the listing's two). At 1e4 bodies most of them do almost no work, so the
step's time is close to the number of nodes times what each costs. This measures that cost for
chains of one kind of node, each node depending on the one before (one stream):

- `kernel_1`:   a one-thread kernel that adds 1 to a counter;
- `memset`:     zeroing a 4-byte array (`array.zero_()`);
- `if_false`:   a conditional node (wp.capture_if) whose flag is 0, its body one kernel_1;
- `if_true`:    the same with the flag at 1 (the body runs);
- `if_else`:    a conditional node with both branches (flag 0: the else branch, one kernel_1);
- `if_in_if`:   a conditional node (flag 0, its else branch running) holding an if_false;
- `<force kernel>_full`: the vertex or edge force kernel (kernels/contact.py) over an empty list
  of a small pour, launched with eight 256-thread blocks per SM (the looping launches before the
  fourteenth session);
- `<force kernel>_wave`: the same launched with the threads the device holds at once
  (launching.wave): the blocks past those find their list done and only add waves;
- `<force kernel>_one_entry`: the same over a list of one entry (the first of its family): the
  latency of one thread's whole evaluation.

Then the same for the parts of a step of the settled 1e4 pile (bench_pour.build): the captured
block's step, chains of `--nodes` contact passes alone (CollisionPipeline.contact, list kept) and
of the rest of a step alone (motion check, force zeroing, integration, step counter).

Prints a table (µs per node, median over repeats of a graph of `--nodes` nodes) and writes JSON
with the device, Warp version and settings. The baseline is a graph of the same number of
kernel_1 nodes, measured in the same run.

    python benchmarks/graph_nodes.py --out graph_nodes.json
"""
from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import warp as wp

from bench_pour import build, timed
from dpdem_warp.kernels.contact import edge_contact_forces, vertex_contact_forces
from dpdem_warp.launching import wave
from dpdem_warp.simulator import Simulator
from pile_tile import REFERENCE_SPEED

wp.set_module_options({"enable_backward": False})


@wp.kernel
def bump(counter: wp.array(dtype=wp.int32)):
    counter[0] = counter[0] + 1


def time_graph(fn, reps: int, device) -> float:
    """Median seconds of one launch of the graph captured from fn()."""
    with wp.ScopedCapture(device=device) as cap:
        fn()
    wp.capture_launch(cap.graph)
    return timed(lambda: wp.capture_launch(cap.graph), reps, device)


def step_parts(dev, steps: int, repeats: int) -> dict:
    """Seconds per step of the settled 1e4 pile: the captured block, and chains of `steps`
    contact passes or rest-of-step launches alone (each as one graph)."""
    model, state = build(10000, dev)
    sim = Simulator(model, state, reference_speed=REFERENCE_SPEED)
    sim.run(3 * sim.block_steps)  # settles the seams' history; loads the kernels, captures the block
    c = sim.collision
    out = {"captured block": timed(lambda: sim.run(sim.block_steps), repeats, dev) / sim.block_steps}
    even = steps + steps % 2  # the history's two sides end as they began
    out["contact pass"] = time_graph(lambda: [c.contact(sim.bodies, sim.law) for _ in range(even)], repeats,
                                     dev) / even

    # the rest of a step: the integration with the motion check (the forces are zeroed in the pass)
    out["rest of the step"] = time_graph(lambda: [sim.integrate() for _ in range(steps)], repeats, dev) / steps
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--nodes", type=int, default=100, help="nodes in each chain")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--out", default="graph_nodes.json")
    args = ap.parse_args()
    wp.init()
    dev = wp.get_device(args.device)
    if not dev.is_cuda:
        raise SystemExit("graph_nodes.py measures CUDA graphs: give a CUDA --device")
    counter = wp.zeros(1, dtype=wp.int32, device=dev)
    flag0 = wp.zeros(1, dtype=wp.int32, device=dev)
    flag1 = wp.ones(1, dtype=wp.int32, device=dev)
    word = wp.zeros(1, dtype=wp.int32, device=dev)
    nodes = args.nodes

    def kernel_1():
        wp.launch(bump, 1, [counter], device=dev)

    chains = {
        "kernel_1": kernel_1,
        "memset": lambda: word.zero_(),
        "if_false": lambda: wp.capture_if(flag0, on_true=kernel_1),
        "if_true": lambda: wp.capture_if(flag1, on_true=kernel_1),
        "if_else": lambda: wp.capture_if(flag0, on_true=kernel_1, on_false=kernel_1),
        "if_in_if": lambda: wp.capture_if(flag0, on_false=lambda: wp.capture_if(flag0, on_true=kernel_1)),
    }
    model, state = build(1000, dev)
    sim = Simulator(model, state, reference_speed=REFERENCE_SPEED)
    sim.run(sim.block_steps)  # compiles the kernels
    c = sim.collision
    halt = [c.never] if hasattr(c, "never") else []  # the kernels' halt flag (since 2026-12-14)
    h_in, h_out = c.hist
    h_out.used.zero_()  # empty lists: every thread of the force kernels finds nothing to do
    resources = {}
    for k in (vertex_contact_forces, edge_contact_forces):
        full = (8 * dev.sm_count * 256, 256)  # eight 256-thread blocks per SM
        one = wave(k, dev)
        resources[k.key] = dict(wp.get_cuda_kernel_properties(k, dev), full_threads=full[0], wave_threads=one.threads,
                                wave_block=one.block)
        inputs = [model.geometry, sim.bodies, sim.law, c.pairs, h_in, h_out] + halt
        for tag, (w, b) in (("full", full), ("wave", one)):
            chains[f"{k.key}_{tag}"] = (lambda k=k, w=w, b=b, inputs=inputs:
                                        wp.launch(k, w, [*inputs, w], device=dev, block_dim=b))
    wp.load_module(device=dev)
    rows = {}
    for name, node in chains.items():
        t = time_graph(lambda node=node: [node() for _ in range(nodes)], args.repeats, dev)
        rows[name] = t / nodes
    # one entry in each family's list: the latency of one thread's whole evaluation
    h_out.used.assign(np.array([h_out.used.numpy()[0], 1, 1], dtype=np.int32))
    for k in (vertex_contact_forces, edge_contact_forces):
        w, b = wave(k, dev)
        inputs = [model.geometry, sim.bodies, sim.law, c.pairs, h_in, h_out] + halt
        t = time_graph(lambda k=k, w=w, b=b, inputs=inputs:
                       [wp.launch(k, w, [*inputs, w], device=dev, block_dim=b) for _ in range(nodes)], args.repeats, dev)
        rows[f"{k.key}_one_entry"] = t / nodes
    parts = step_parts(dev, nodes, args.repeats)
    info = dict(device=dev.name, alias=dev.alias, sm_count=dev.sm_count, warp=wp.__version__, host=platform.node(),
                nodes=nodes, repeats=args.repeats, bodies=model.n_bodies, date=time.strftime("%Y-%m-%d %H:%M:%S"), kernels=resources)
    with open(args.out + ".tmp", "w") as f:
        json.dump(dict(info=info, us_per_node={k: 1e6 * v for k, v in rows.items()},
                       us_per_step_1e4={k: 1e6 * v for k, v in parts.items()}), f, indent=1)
    Path(args.out + ".tmp").replace(args.out)
    print(f"graph nodes on {dev.name}, Warp {wp.__version__}: chains of {nodes}, medians of {args.repeats}")
    base = rows["kernel_1"]
    for name, t in rows.items():
        print(f"{name:>18} {1e6 * t:8.2f} us/node  {t / base:6.2f} x kernel_1")
    for key, r in resources.items():
        print(f"{key:>18} {r}")
    for name, t in parts.items():
        print(f"1e4 pile, {name:>24}: {1e6 * t:8.2f} us per step")


if __name__ == "__main__":
    main()
