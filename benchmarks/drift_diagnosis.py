"""Can the learned models see the stem drift that d-FPC acts on? Offline, on recorded sim episodes.

    .venv/bin/python benchmarks/drift_diagnosis.py --model workstation/models/default --data data/sim-eval
    .venv/bin/python benchmarks/drift_diagnosis.py --model M --data D --clm OTHER_MODEL_DIR --json out.json

d-FPC corrects the yaw by the *predicted change* of the stem location over the horizon,
s_hat_{t+k} - s_t. For every window of c + h frames in contact (sim ground truth s known
at both ends) this reports, for k = 1, 5, 10:

- ``truth_velocity``: how predictable the true drift s_{t+k} - s_t is at all, from the true
  velocity over the context ((s_t - s_{t-4}) / 4 * k): correlation and mean |error|;
- ``clm_on_actual``: the CLM read on the *actual* future frame minus the CLM on frame t,
  against the true drift: the best any forward model could give d-FPC through this CLM;
- ``tfm_then_clm``: the CLM on the TFM's predicted frame minus the CLM on frame t (what
  learned d-FPC uses), against the CLM on the actual frame (the TFM's own share of the error)
  and against the truth;
- the CLM's mean |s_hat - s| on the context's last frame.

``copy`` is the mean |true drift| (the error of predicting no drift). ``--clm DIR`` swaps in
the CLM of another model folder (e.g. one trained on other data) to see what it changes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    if len(a) < 3 or float(np.std(a)) == 0.0 or float(np.std(b)) == 0.0:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


def diagnose(model: Path, data: Path, clm_dir: Path | None = None, stride: int = 4,
             threads: int = 1) -> dict[str, Any]:
    import torch

    from workstation.data.dataset import FrameCache, WindowDataset
    from workstation.models.folder import load_clm, load_model_folder

    torch.set_num_threads(threads)
    bundle = load_model_folder(model)
    tfm = bundle.tfm.eval()
    clm = (load_clm(clm_dir) if clm_dir is not None else bundle.clm).eval()
    cfg = tfm.config
    c, h = cfg.context, cfg.horizon
    fc = FrameCache.build(data, None, progress=False)
    ds = WindowDataset(fc, fc.episode_names, bundle.scaler, cfg.window, stride)
    ref_of = {e.name: e.reference for e in fc.episodes}
    s_ctx, s_act, s_pred, s_true = [], [], [], []
    with torch.no_grad():
        for i in range(len(ds)):
            frames, poses, truth = ds[i]
            row = ds.starts[i]
            episode = next(e for e in fc.episodes if e.start <= row < e.start + e.count)
            ref = torch.from_numpy(np.asarray(fc.frames[ref_of[episode.name]], np.float32) / 255.0)
            pred = tfm(frames[None, :c], poses[None])[0]  # (h, 3, H, W)
            s_ctx.append(clm(frames[:c] - ref).numpy())
            s_act.append(clm(frames[c:] - ref).numpy())
            s_pred.append(clm(pred - ref).numpy())
            s_true.append(truth.numpy())
    ctx, act, prd, tru = (np.asarray(x, np.float64) for x in (s_ctx, s_act, s_pred, s_true))
    ok = np.isfinite(tru[:, 0]) & np.isfinite(tru[:, c - 1]) & np.isfinite(tru[:, -1])
    if not ok.any():
        raise SystemExit(f"{data}: no window in contact from start to end (ground truth needed)")
    now_true, now_clm = tru[ok, c - 1], ctx[ok, c - 1]
    out: dict[str, Any] = {"model": str(model), "clm": str(clm_dir or model), "data": str(data),
                           "windows_in_contact": int(ok.sum()),
                           "clm_abs_error_now": float(np.abs(now_clm - now_true).mean()), "k": {}}
    for k in (1, 5, 10):
        if k > h:
            continue
        drift = tru[ok, c - 1 + k] - now_true
        vel = k * (now_true - tru[ok, 0]) / (c - 1)
        d_act = act[ok, k - 1] - now_clm
        d_pred = prd[ok, k - 1] - now_clm
        out["k"][str(k)] = {
            "copy": float(np.abs(drift).mean()),
            "truth_velocity": {"corr": _corr(vel, drift), "abs_error": float(np.abs(vel - drift).mean())},
            "clm_on_actual": {"corr": _corr(d_act, drift), "abs_error": float(np.abs(d_act - drift).mean())},
            "tfm_then_clm": {"corr_vs_truth": _corr(d_pred, drift),
                             "corr_vs_clm_on_actual": _corr(d_pred, d_act),
                             "abs_error_vs_truth": float(np.abs(d_pred - drift).mean()),
                             "mean_abs_predicted": float(np.abs(d_pred).mean())},
        }
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path, required=True, help="model folder (TFM + CLM)")
    p.add_argument("--data", type=Path, required=True, help="recorded sim episodes (ground truth s)")
    p.add_argument("--clm", type=Path, default=None, help="take the CLM from this model folder instead")
    p.add_argument("--stride", type=int, default=4)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    if args.stride < 1 or args.threads < 1:
        p.error("--stride and --threads must be >= 1")
    for path in (args.model, args.data) + ((args.clm,) if args.clm else ()):
        if not path.is_dir():
            p.error(f"{path}: not a folder")
    r = diagnose(args.model, args.data, args.clm, args.stride, args.threads)
    print(f"{r['windows_in_contact']} windows in contact; "
          f"CLM |s_hat - s| on frame t: {r['clm_abs_error_now']:.4f}")
    print(f"{'k':>3} {'|drift|':>8} {'truth vel corr':>15} {'CLM-actual corr':>16} {'TFM+CLM corr':>13} "
          f"{'TFM+CLM |err|':>14} {'|pred drift|':>13}")
    for k, v in r["k"].items():
        tc = v["tfm_then_clm"]
        print(f"{k:>3} {v['copy']:8.4f} {v['truth_velocity']['corr']:15.3f} "
              f"{v['clm_on_actual']['corr']:16.3f} {tc['corr_vs_truth']:13.3f} "
              f"{tc['abs_error_vs_truth']:14.4f} {tc['mean_abs_predicted']:13.4f}")
    if args.json:
        args.json.write_text(json.dumps(r, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
