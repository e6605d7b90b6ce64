"""Throughput of the Python adapters: steps/s and camera frames/s, (a) direct (the simulator
object in this process: expert action, step, render every camera) and (b) over Zenoh (the adapter
as a subprocess in lockstep, expert mode, paced by empty-ack actions from this process).

    .venv/bin/python sim_adapters/python/bench.py [--steps 200] [--width 200 --height 66]
        [--only mujoco_car,highway,jsbsim_flyer] [--rust]   # --rust adds the Rust built-ins
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent / "tests"))
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import conftest  # noqa: E402  (the tests' process harness)
from equibridge_adapters.simulator import RigConfig  # noqa: E402

ADAPTERS = ["mujoco_car", "highway", "jsbsim_flyer"]


def make_direct(name: str, rig: RigConfig):
    if name == "mujoco_car":
        from equibridge_adapters.mujoco_car import MujocoCar
        return MujocoCar(rig), "rural"
    if name == "highway":
        from equibridge_adapters.highway import HighwaySim
        return HighwaySim(rig), "day"
    from equibridge_adapters.jsbsim_flyer import JsbsimFlyer
    return JsbsimFlyer(rig), "park"


def bench_direct(name: str, steps: int, rig: RigConfig) -> tuple[float, float, float]:
    sim, theme = make_direct(name, rig)
    sim.reset(1, theme, 40.0 if name == "jsbsim_flyer" else 8.0, 1)
    n_cams = len(sim.cameras())
    t0 = time.perf_counter()
    for _ in range(steps):
        sim.step(sim.expert_action())
        sim.render()
    dt = time.perf_counter() - t0
    # Physics alone (no rendering).
    sim.reset(1, theme, 40.0 if name == "jsbsim_flyer" else 8.0, 1)
    t1 = time.perf_counter()
    for _ in range(steps):
        sim.step(sim.expert_action())
    dt_phys = time.perf_counter() - t1
    sim.close()
    return steps / dt, steps * n_cams / dt, steps / dt_phys


def bench_zenoh(case: str, steps: int, width: int, height: int) -> tuple[float, float]:
    conftest.WIDTH, conftest.HEIGHT = width, height
    h = conftest.start(case)
    try:
        c = h.client
        n_cams = len(c.info["cameras"])
        ep = c.reset(1, driver="expert", max_steps=steps + 1)
        c.next_frame(ep, 0, timeout=30)
        t0 = time.perf_counter()
        for t in range(steps):
            c.send_action(ep, t, [])
            c.next_frame(ep, t + 1, timeout=30)
        dt = time.perf_counter() - t0
        c.stop()
        return steps / dt, steps * n_cams / dt
    finally:
        conftest.stop(h)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--width", type=int, default=200)
    p.add_argument("--height", type=int, default=66)
    p.add_argument("--only", default=",".join(ADAPTERS))
    p.add_argument("--rust", action="store_true", help="also the Rust built-ins over Zenoh ($EQUIBRIDGE_BIN)")
    a = p.parse_args()
    rig = RigConfig(0.25, a.width, a.height)
    print(f"{a.width}x{a.height} images, {a.steps} steps each, {os.cpu_count()} CPUs")
    print(f"{'simulator':<14} {'direct steps/s':>15} {'frames/s':>9} {'no-render steps/s':>18} "
          f"{'zenoh steps/s':>14} {'frames/s':>9}")
    for name in [n for n in a.only.split(",") if n]:
        d_steps, d_frames, phys = bench_direct(name, a.steps, rig)
        z_steps, z_frames = bench_zenoh(name, a.steps, a.width, a.height)
        print(f"{name:<14} {d_steps:>15.1f} {d_frames:>9.1f} {phys:>18.0f} {z_steps:>14.1f} {z_frames:>9.1f}",
              flush=True)
    if a.rust:
        for case in ("rust-ground", "rust-flying"):
            z_steps, z_frames = bench_zenoh(case, a.steps, a.width, a.height)
            print(f"{case:<14} {'':>15} {'':>9} {'':>18} {z_steps:>14.1f} {z_frames:>9.1f}", flush=True)


if __name__ == "__main__":
    main()
