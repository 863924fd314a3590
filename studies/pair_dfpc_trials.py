"""Closed loop: d-FPC reading the TFM's predictions with the pair localiser instead of the CLM.

    .venv/bin/python studies/drift_diagnosis.py --model workstation/models/default \\
        --data data/sim-eval --pair-train data/sim-train --pair-save pair.pt
    .venv/bin/python studies/pair_dfpc_trials.py --pair pair.pt --seed 101 --scales 1,3

The question ``drift_diagnosis.py`` leaves: with a localiser that *can* read the drift between
two frames (the pair localiser, trained on labelled pushes), does d-FPC on the shipped TFM's
predicted frames get fewer slips than PD? For the single-stem linear push in zones 1-3, the
lockstep sim, the gains the model folder ships (controller.toml) and the experiment's metrics,
it runs:

- ``pd`` and ``dfpc`` exactly as ``tfm-workstation experiment`` does (with the shipped folder,
  d-FPC reads its drift head);
- ``dfpc-pair xS``: s_hat_k = s_t + S * pair(x_t, x_hat_{t+k}), s_t from the CLM, the
  prediction x_hat from the same exported TFM; S scales the read drift (the pair localiser
  reads the TFM's frames at about a fifth of the true drift's size).

Use a seed the tables do not report (101 is the one the gains were tuned on). Not part of
the shipped system: the pair localiser is trained on ground truth only the sim has.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from pair_localiser import pair_net, pair_read
from trial_args import refuse_evaluation_seed


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pair", type=Path, required=True,
                   help="pair localiser weights (drift_diagnosis --pair-save)")
    p.add_argument("--model", type=Path, default=None, help="model folder (default: the shipped one)")
    p.add_argument("--seed", type=int, default=101)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--scales", default="1", help="comma-separated multipliers of the read drift")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    try:
        scales = [float(x) for x in args.scales.split(",")]
    except ValueError:
        p.error(f"--scales: expected comma-separated numbers, got {args.scales!r}")
    if not args.pair.is_file():
        p.error(f"{args.pair}: no such file")
    if not 1 <= args.repeats <= 50 or not all(np.isfinite(scales)):
        p.error("--repeats must be 1..50 and --scales finite")
    refuse_evaluation_seed(p, args.seed)

    import torch

    from workstation.control.loop import PredictionRequest, SHatPrediction
    from workstation.control.stack import load_models, load_stack
    from workstation.experiment.config import ExperimentConfig
    from workstation.experiment.results import plan_trials
    from workstation.experiment.runner import run_trial

    torch.set_num_threads(1)
    pair = pair_net()
    pair.load_state_dict(torch.load(args.pair, weights_only=True))
    pair.eval()
    models = load_models(args.model)
    predictor, scaler = models.predictor, models.scaler  # exported TFM + CLM; pose scaler

    class PairSHat:
        def __init__(self, scale: float) -> None:
            self.scale = scale

        def __call__(self, req: PredictionRequest) -> SHatPrediction:
            poses = np.asarray(scaler.transform(req.poses), np.float32)
            out = predictor.step(req.frames, poses, req.reference)
            ref = torch.from_numpy(req.reference)
            pred = torch.from_numpy(np.asarray(out.pred, np.float32)) - ref  # (h, 3, H, W)
            now = (torch.from_numpy(req.frames[-1]) - ref).expand_as(pred)
            with torch.no_grad():
                drift = pair_read(pair, now, pred)  # (h,)
            return SHatPrediction(out.s_now + self.scale * drift, np.asarray(out.pred))

    stack = load_stack(models)
    cfg = ExperimentConfig()
    specs = plan_trials(args.seed, ["pd"], ["linear"], ["single"], [1, 2, 3], args.repeats)
    runs: list[tuple[str, Any, str]] = [("pd", stack, "pd"), ("dfpc", stack, "dfpc")]
    runs += [(f"dfpc-pair x{s:g}", replace(stack, s_hat=PairSHat(s)), "dfpc") for s in scales]
    rows = []
    for name, m, controller in runs:
        for zone in (1, 2, 3):
            ms = [run_trial(replace(sp, controller=controller), cfg, m).metrics
                  for sp in specs if sp.zone == zone]
            rows.append({"controller": name, "zone": zone, "trials": len(ms),
                         "max_disp_mean": float(np.mean([x.max_disp for x in ms])),
                         "slips_mean": float(np.mean([x.slips for x in ms]))})
            print(f"{name:>14} zone {zone}: max disp {rows[-1]['max_disp_mean']:.4f}  "
                  f"slips {rows[-1]['slips_mean']:.1f}", flush=True)
    if args.json:
        out = {"seed": args.seed, "repeats": args.repeats, "rows": rows}
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
