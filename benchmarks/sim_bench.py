"""Speed of the simulated world: physics steps per second and real-time factor, with the camera at 60 Hz.

    .venv/bin/python benchmarks/sim_bench.py                       # single + cluster, 1 ms and 2 ms
    .venv/bin/python benchmarks/sim_bench.py --scenes single --timesteps-s 0.001 --pushes 1 --json out.json

Each case runs ``--pushes`` default reference pushes (triangular velocity profile
over the scene's suggested distance and duration, then 0.3 s at rest) in fresh
worlds, timing every physics step and every 60 Hz render separately. The
real-time factor is sim time / wall time of the whole loop; > 1 is faster than
real time; ``real_time_factor_cpu`` divides by the CPU time the process got
instead, which stays meaningful on a loaded shared machine. Prints one JSON
object (p50 / p99 in ms) and the load average it ran under.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from workstation.sim.scene import SceneConfig
from workstation.sim.world import SimWorld

CAMERA_RATE_HZ = 60.0


def _pct(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs, float) * 1e3
    return {"p50": round(float(np.percentile(a, 50)), 4), "p99": round(float(np.percentile(a, 99)), 4)}


def bench_case(scene: str, timestep_s: float, pushes: int, render: bool) -> dict[str, object]:
    step_s: list[float] = []
    render_s: list[float] = []
    sim_time = 0.0
    wall = 0.0
    cpu = 0.0
    for k in range(pushes):
        cfg = SceneConfig(scene=scene, zone=1 + k % 3, seed=k)
        world = SimWorld(cfg, timestep_s=timestep_s)
        total = cfg.push_duration_s
        peak = 2.0 * cfg.push_distance_m / total
        steps = round((total + 0.3) / timestep_s)
        frame_every = max(1, round(1.0 / CAMERA_RATE_HZ / timestep_s))
        start = time.perf_counter()
        cpu_start = time.process_time()
        for i in range(steps):
            t = i * timestep_s
            v = peak * min(t, total - t) / (total / 2.0) if t < total else 0.0
            t0 = time.perf_counter()
            world.step(np.array([0.0, cfg.direction * v, 0.0]), np.zeros(3))
            t1 = time.perf_counter()
            step_s.append(t1 - t0)
            if render and i % frame_every == 0:
                world.render()
                render_s.append(time.perf_counter() - t1)
        wall += time.perf_counter() - start
        cpu += time.process_time() - cpu_start
        sim_time += steps * timestep_s
    out: dict[str, object] = {
        "scene": scene, "timestep_s": timestep_s, "render_60hz": render, "pushes": pushes,
        "steps": len(step_s), "steps_per_s": round(len(step_s) / wall, 1),
        "real_time_factor": round(sim_time / wall, 3),
        # CPU time is what this process got: on a shared, loaded machine the wall figure drops,
        # this one does not (much). Both are reported; neither is a promise for other CPUs.
        "real_time_factor_cpu": round(sim_time / cpu, 3),
        "step_ms": _pct(step_s),
    }
    if render:
        out["render_ms"] = _pct(render_s)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", nargs="+", default=["single", "cluster"], choices=["single", "cluster"])
    p.add_argument("--timesteps-s", nargs="+", type=float, default=[0.001, 0.002])
    p.add_argument("--pushes", type=int, default=3, help="pushes per case (zones 1, 2, 3, ...)")
    p.add_argument("--no-physics-only", action="store_true", help="skip the runs without rendering")
    p.add_argument("--json", type=Path, help="also write the result here")
    args = p.parse_args(argv)
    if not 1 <= args.pushes <= 50:
        p.error(f"--pushes must be in [1, 50], got {args.pushes}")
    cases = []
    for scene in args.scenes:
        for dt in args.timesteps_s:
            if not args.no_physics_only:
                cases.append(bench_case(scene, dt, args.pushes, render=False))
            cases.append(bench_case(scene, dt, args.pushes, render=True))
    result = {"benchmark": "sim", "load_average_1min": round(os.getloadavg()[0], 2),
              "cpu_count": os.cpu_count(), "cases": cases}
    text = json.dumps(result, indent=2)
    print(text)
    if args.json is not None:
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
