"""A ship-like kinematic body driven through a broken-ice field of many floes (Python API example).

    python examples/ship_in_broken_ice.py                        # 1e5 floes (meant for a GPU)
    python examples/ship_in_broken_ice.py --floes 50 --steps 200 --device cpu --out runs/ship_small

The field: floes of a power-law size distribution (equivalent diameter 2-8 m, exponent 2), 1 m
thick, random convex 5-8-gon outlines, at an ice concentration of 0.2 (circle packing of
random sequential addition limits it to about 0.3), in a channel ahead of a 40 m × 10 m ship moving
at 2 m/s along +x. Writes runs/ship_in_ice/{results.h5, timeline.usd, checkpoint.h5}; the load on
the ship is the series loads/ship in results.h5 (`dpdem plot runs/ship_in_ice` draws it).

No water phase exists yet (SPEC §6 is not implemented): gravity is switched off and the floes
keep their floating draft because all contacts between vertical-sided floes and the wall-sided
hull are horizontal. When a water phase lands, add it with ``scene.add_phase`` and restore gravity.
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np


def build(n_floes: int, seed: int = 1, speed: float = 2.0, concentration: float = 0.2):
    from dpdem_warp.api import PowerLaw, Scene

    sizes = PowerLaw(2.0, 8.0, 2.0)
    scene = Scene("ship_in_ice", gravity=(0.0, 0.0, 0.0), seed=seed,
                  description=f"{n_floes} floes, power-law sizes 2-8 m, ship 40 x 10 m at {speed} m/s")
    ice = scene.material("ice", density=917.0, young=5.0e8, poisson=0.3, friction=0.3, restitution=0.3)
    steel = scene.material("steel", density=7850.0, young=2.0e9, poisson=0.3, friction=0.1, restitution=0.3)
    scene.pair(ice, steel, friction=0.1)
    area = n_floes * sizes.mean_area(np.random.default_rng(seed)) / concentration
    width = max(60.0, math.sqrt(area) / 2.0)
    length = area / width
    scene.add_floe_field(ice, region=(0.0, -width / 2, length, width / 2), thickness=1.0, n_floes=n_floes,
                         sizes=sizes)
    scene.add_ship(steel, length=40.0, beam=10.0, depth=4.0, position=(-22.0, 0.0), speed=speed, name="ship")
    scene.add_water(0.0)  # water plane in the USD (no buoyancy force yet, see the module docstring)
    return scene


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--floes", type=int, default=100_000)
    p.add_argument("--device", default="auto")
    p.add_argument("--duration", type=float, default=None, help="simulated time [s] (default 10 s)")
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--out", default="runs/ship_in_ice")
    p.add_argument("--no-usd", action="store_true")
    p.add_argument("--every", type=int, default=1000, help="steps between progress lines of the callback")
    a = p.parse_args(argv)

    import warp as wp

    wp.config.log_level = wp.LOG_ERROR
    from dpdem_warp.api import run
    from dpdem_warp.runner import resolve_device

    device = resolve_device(a.device)
    t0 = time.perf_counter()
    scene = build(a.floes)
    sim = scene.simulator(device=device, max_pairs_per_body=24)
    print(f"{scene.n_bodies} bodies on {device}, built in {time.perf_counter() - t0:.1f} s; "
          f"dt = {sim.dt:.3g} s (stable limit {sim.dt_stable:.3g} s)")
    ship = sim.model.body_names.index("ship")

    def report(s):
        st = s.state.numpy()
        print(f"  t = {s.time:7.3f} s  ship x = {st['x'][ship, 0]:8.2f} m  load on ship Fx = {st['f'][ship, 0]:10.4g} N")

    duration = a.duration if (a.duration is not None or a.steps is not None) else 10.0
    runner = run(sim, out=a.out, scene=scene, duration=duration, steps=a.steps, callback=report, every=a.every,
                 overwrite=True, usd=not a.no_usd, output_interval=0.1, series_interval=0.01)
    s = runner.summary
    print(f"{s.status}: {s.steps_done} steps, t = {s.time:.4g} s, {s.steps_per_s:.4g} steps/s, "
          f"{s.steps_per_s * scene.n_bodies:.3g} element-steps/s; outputs in {a.out}")
    return runner


if __name__ == "__main__":
    main()
