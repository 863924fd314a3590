"""Grid of controller gains on a tuning seed: single stem, linear push, zones 1-3.

    .venv/bin/python studies/gain_sweep.py --controller pd --kp 7,10,14 --kd 1,2,3
    .venv/bin/python studies/gain_sweep.py --controller dfpc --model runs/closed \\
        --kp 0.7,1,1.3 --kd 0.1,0.2,0.3 --json sweep.json

How the gains a model folder ships (``workstation/models/default/controller.toml``) are
chosen. Every (kp, kd) pair runs the same trials as ``tfm-workstation experiment
--trajectories linear --scenes single --zones 1,2,3`` (same scenes per seed for every
setting, the lockstep sim, the experiment's metrics and latency model), with the other gains
from the folder's controller.toml. For d-FPC kp and kd are the
per-horizon-step gains (one value for every step, or spread by ``--profile``;
``dfpc-oracle`` runs d-FPC on the oracle forward model). Prints mean max displacement and slip
instances per zone and a score, the two thesis metrics weighted equally, each as a share of
open loop's on the same scenes (mean over zones of slips / open-loop slips + max
displacement / open-loop max displacement; lower is better, open loop scores 2), and writes
them with ``--json``. The setting with the lowest score is the one to take. It refuses the
registered evaluation seeds (workstation/experiment/seeds.toml): tune on the tuning seed (101);
the gains picked here then run on an evaluation seed with ``experiment``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from trial_args import add_selection, checked_selection

from protocol.settings import ConfigError

PROFILES = ("uniform", "ramp", "late")


def spread(value: float, horizon: int, profile: str) -> tuple[float, ...]:
    """Per-step gains over ``horizon`` steps that sum to ``horizon * value``."""
    if profile == "uniform":
        return (value,)
    if profile == "ramp":
        w = np.arange(1, horizon + 1, dtype=float)
    else:
        w = (np.arange(1, horizon + 1) > horizon // 2).astype(float)
    return tuple(float(v) for v in value * horizon * w / w.sum())


def _floats(text: str, name: str, p: argparse.ArgumentParser) -> list[float]:
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        p.error(f"--{name}: expected comma-separated numbers, got {text!r}")
    if not values or not all(np.isfinite(values)) or min(values) < 0:
        p.error(f"--{name}: expected finite numbers >= 0, got {text!r}")
    return values


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--controller", choices=("pd", "dfpc", "dfpc-oracle"), required=True)
    p.add_argument("--profile", choices=PROFILES, default="uniform",
                   help="d-FPC: how kp and kd spread over the horizon steps, each summing to h x the "
                        "value given (uniform: the same at every step; ramp: in proportion to i; "
                        "late: only the second half of the horizon)")
    p.add_argument("--derivative", choices=("time", "horizon"), default=None,
                   help="d-FPC's de/dt (the folder's dfpc_derivative unless given; docs/controller.md)")
    p.add_argument("--kp", required=True, help="comma-separated kp values")
    p.add_argument("--kd", required=True, help="comma-separated kd values")
    p.add_argument("--model", type=Path, default=None, help="model folder (default: the shipped one)")
    add_selection(p, repeats=5)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--latency", default="measured",
                   help="latency applied in sim time, as `tfm-workstation experiment --latency` (default "
                        "measured: the controller's step benched on this machine at start)")
    args = p.parse_args(argv)
    kps, kds = _floats(args.kp, "kp", p), _floats(args.kd, "kd", p)
    zones = checked_selection(p, args)
    if args.model is not None and not args.model.is_dir():
        p.error(f"--model {args.model}: not a folder")
    if len(kps) * len(kds) > 64:
        p.error("at most 64 settings a sweep")
    from workstation.experiment.latency import parse_latency

    try:
        parse_latency(args.latency)
    except ConfigError as exc:
        p.error(str(exc))

    import torch

    from workstation.control.config import load_control_config
    from workstation.control.stack import build_stack, folder_gains, load_models
    from workstation.experiment.config import ExperimentConfig
    from workstation.experiment.latency import latency_plan
    from workstation.experiment.results import cell_rows, plan_trials
    from workstation.experiment.runner import run_trial

    torch.set_num_threads(1)
    models = load_models(args.model)
    ctrl, contact = load_control_config(None, base=folder_gains(args.model))
    if args.derivative is not None:
        ctrl = replace(ctrl, dfpc_derivative=args.derivative)
    cfg = ExperimentConfig()
    specs = plan_trials(args.seed, [args.controller], ["linear"], ["single"], zones, args.repeats)
    # One latency for the whole sweep (it depends on the predictor, not on the gains).
    base = build_stack(models, ctrl, contact)
    latency = latency_plan(args.latency, cfg, base, ["open-loop", args.controller], log=print).ms
    print(f"latency (ms of sim time): {latency}", flush=True)

    def cells(controller: str, c: Any) -> dict[str, dict[str, Any]]:
        """Per zone: the experiment's own cell row (mean max displacement, mean slips, ...)."""
        stack = build_stack(models, c, contact)
        results = [run_trial(replace(sp, controller=controller), cfg, stack, latency_ms=latency[controller])
                   for sp in specs]
        return {str(row["zone"]): row for row in cell_rows(results)}

    open_loop = cells("open-loop", ctrl)

    def score(zs: dict[str, dict[str, Any]]) -> float:
        return float(np.mean([zs[z]["slip_mean"] / open_loop[z]["slip_mean"]
                              + zs[z]["max_disp_mean"] / open_loop[z]["max_disp_mean"] for z in zs]))

    def line(zs: dict[str, dict[str, Any]]) -> str:
        return "  ".join(f"z{z} {v['max_disp_mean']:.4f} / {v['slip_mean']:4.1f}" for z, v in zs.items())

    print(f"open loop: {line(open_loop)}", flush=True)
    rows: list[dict[str, Any]] = []
    for kp, kd in itertools.product(kps, kds):
        gains = ({"pd_kp": kp, "pd_kd": kd} if args.controller == "pd"
                 else {"dfpc_kp": spread(kp, models.horizon, args.profile),
                       "dfpc_kd": spread(kd, models.horizon, args.profile)})
        c = replace(ctrl, **gains)
        t0 = time.perf_counter()
        zs = cells(args.controller, c)
        rows.append({"kp": kp, "kd": kd, "zones": zs, "score": score(zs)})
        print(f"{args.controller} kp {kp:g} kd {kd:g}: {line(zs)}  score {rows[-1]['score']:.3f}  "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    best = min(rows, key=lambda r: r["score"])
    print(f"lowest score: kp {best['kp']:g} kd {best['kd']:g} ({best['score']:.3f})")
    if args.json:
        out = {"controller": args.controller, "profile": args.profile, "latency_ms": latency,
               "derivative": build_stack(models, ctrl, contact).controller.dfpc_derivative, "seed": args.seed,
               "repeats": args.repeats,
               "model": str(args.model or "default"), "open_loop": open_loop, "rows": rows,
               "best": {"kp": best["kp"], "kd": best["kd"], "score": best["score"]}}
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
