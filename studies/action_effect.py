"""How much does the controller's own yaw move the stem within the prediction horizon?

    .venv/bin/python studies/action_effect.py --seed 101 --repeats 2 --json action_effect.json

d-FPC (thesis eq. 4.1-4.2) acts on the predicted stem locations over the horizon, and
a predictive law can only beat a reactive one by what the prediction tells it that
the present does not: where the stem is going, and what its own action will do about
it. This measures both with the oracle (the sim itself rolled forward,
workstation/experiment/oracle.py) on closed-loop pushes: trials of single stem, linear
push, zones 1-3 run under ``--controller`` with the shipped folder's gains; at every ``--every``-th
control step in contact the world is rolled forward ``--horizon`` frames three times,
with the residual yaw rate held at -R, 0 and +R rad/s (``--rate``), and restored. Per
horizon step k it reports, medians over the samples:

- **drift**: |s_k(0) - s_now|, where the stem goes with no further correction;
- **effect of 1 rad/s**: |s_k(+R) - s_k(-R)| / 2R, what a yaw rate held from now changes;
- **sign agreement**: how often s_k(+R) - s_k(-R) has the sign the controllers assume
  (``stem_shift_sign``, docs/controller.md), among samples where it is above 1e-5;
- **step response**: g (s_k(+R) - s_k(-R)) / 2R, signed, its median and mean: what a
  linear action-conditioned forecast adds per rad/s of g u held from now
  (``studies/pfc_trials.py --step FILE`` reads it from ``--json``).

The rotation is about the stem's contact line, so it leaves s where it is at first and
moves it only through what the new angle does to the sliding afterwards.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from trial_args import add_selection, check_rate, checked_selection


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--controller", choices=("open-loop", "pd", "dfpc", "dfpc-oracle"), default="pd",
                   help="what drives the trials (default pd)")
    add_selection(p, repeats=2)
    p.add_argument("--rate", type=float, default=0.5, help="R, the held residual yaw rate (rad/s)")
    p.add_argument("--horizon", type=int, default=10, help="frames rolled forward (default 10)")
    p.add_argument("--every", type=int, default=2, help="probe every N-th control step in contact")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    zones = checked_selection(p, args)
    check_rate(p, args.rate)
    if not 1 <= args.horizon <= 60:
        p.error("--horizon must be 1..60 frames")
    if args.every < 1:
        p.error("--every must be >= 1")

    import torch

    from workstation.control.controllers import stem_shift_sign
    from workstation.control.stack import load_models, load_stack
    from workstation.experiment.config import ExperimentConfig
    from workstation.experiment.oracle import OracleForwardModel
    from workstation.experiment.results import plan_trials
    from workstation.experiment.runner import run_trial

    torch.set_num_threads(1)
    cfg = ExperimentConfig()
    stack = load_stack(load_models(None) if args.controller != "open-loop" else None)
    specs = plan_trials(args.seed, [args.controller], ["linear"], ["single"], zones, args.repeats)

    drift: list[np.ndarray] = []
    effect: list[np.ndarray] = []
    signs: list[np.ndarray] = []
    signed: list[np.ndarray] = []
    state = {"steps": 0}

    def probe(world: Any, motion: Any, now_ns: int) -> None:
        truth = world.truth()
        if not truth.in_contact or truth.s is None:
            return
        state["steps"] += 1
        if state["steps"] % args.every:
            return
        oracle = OracleForwardModel(world, motion, args.horizon, cfg.frame_rate_hz, None, cfg.robot_id)
        s_now, free = oracle.future_s(now_ns, 0.0)
        _, lo = oracle.future_s(now_ns, -args.rate)
        _, hi = oracle.future_s(now_ns, args.rate)
        if s_now is None or not np.all(np.isfinite(free)):
            return
        _, quat = world.finger_pose()
        g = stem_shift_sign(quat, motion.spec.direction if motion.spec is not None else 1)
        drift.append(np.abs(free - s_now))
        effect.append(np.abs(hi - lo) / (2 * args.rate))
        signs.append(np.where(np.abs(hi - lo) > 1e-5, np.sign(hi - lo) * g, 0.0))
        signed.append(g * (hi - lo) / (2 * args.rate))

    t0 = time.perf_counter()
    for sp in specs:
        state["steps"] = 0
        run_trial(replace(sp, controller=args.controller), cfg, stack, frame_hook=probe)
    if not drift:
        print("no control step in contact was probed", file=sys.stderr)
        return 1
    d, e, sg, st = np.stack(drift), np.stack(effect), np.stack(signs), np.stack(signed)
    rows = []
    print(f"{len(d)} samples from {len(specs)} trials under {args.controller}, seed {args.seed}, "
          f"R = {args.rate:g} rad/s ({time.perf_counter() - t0:.0f} s)")
    print("| k | ms ahead | drift, median | effect of 1 rad/s, median | effect / drift | sign as assumed "
          "| step response, median / mean |")
    print("|---|---|---|---|---|---|---|")
    for k in range(args.horizon):
        nonzero = sg[:, k] != 0
        agree = float(np.mean(sg[nonzero, k] > 0)) if nonzero.any() else float("nan")
        row = {"k": k + 1, "ms": (k + 1) * 1e3 / cfg.frame_rate_hz, "drift_median": float(np.median(d[:, k])),
               "effect_per_rad_s_median": float(np.median(e[:, k])),
               "ratio_median": float(np.median(e[:, k] / np.maximum(d[:, k], 1e-9))),
               "sign_agreement": agree, "step_median": float(np.median(st[:, k])),
               "step_mean": float(np.mean(st[:, k]))}
        rows.append(row)
        print(f"| {row['k']} | {row['ms']:.0f} | {row['drift_median']:.5f} | "
              f"{row['effect_per_rad_s_median']:.5f} | {row['ratio_median']:.3f} | {agree:.2f} | "
              f"{row['step_median']:+.5f} / {row['step_mean']:+.5f} |")
    if args.json:
        args.json.write_text(json.dumps({"controller": args.controller, "seed": args.seed,
                                         "repeats": args.repeats, "zones": zones, "rate": args.rate,
                                         "samples": len(d), "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
