"""Offline evaluation of a model folder on recorded episodes (``tfm-workstation eval``).

For every window of c + h frames the TFM predicts frames c .. c+h-1 from the
first c frames and the c + h poses; the same windows are scored for the
copy-last-frame baseline (the last context frame repeated h times). Metrics
per image (``workstation.learning.metrics``) are averaged over all windows and
steps (``mae`` ...), over the last step only (``mae_last`` ...), and per step k.
``clm_location_mae`` is the CLM's mean |s_hat - s_true| on every recorded frame
in contact (ground truth from the sim), input = frame - the episode's
no-contact reference frame.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch

from workstation.data.dataset import FrameCache, WindowDataset, windows_loader
from workstation.learning.metrics import METRICS, image_metrics
from workstation.learning.train import clm_diffs, clm_samples

log = logging.getLogger(__name__)


class _Accumulator:
    """Running sums of per-image metrics, per step."""

    def __init__(self, horizon: int) -> None:
        self.sums = {m: np.zeros(horizon) for m in METRICS}
        self.count = 0

    def add(self, pred: np.ndarray, target: np.ndarray) -> None:
        per = image_metrics(pred, target)  # each (B, h)
        for m in METRICS:
            self.sums[m] += per[m].sum(axis=0)
        self.count += pred.shape[0]

    def summary(self) -> dict[str, Any]:
        n = max(self.count, 1)
        per_step = {m: self.sums[m] / n for m in METRICS}
        out: dict[str, Any] = {m: float(per_step[m].mean()) for m in METRICS}
        out.update({f"{m}_last": float(per_step[m][-1]) for m in METRICS})
        out["per_step"] = [{"k": k + 1, **{m: float(per_step[m][k]) for m in METRICS}}
                           for k in range(len(per_step["mae"]))]
        return out


def _keep_evenly(datasets: tuple[WindowDataset, ...], max_windows: int) -> None:
    """Cut each of these same-window datasets to ``max_windows`` evenly spaced windows (0: all)."""
    n = len(datasets[0])
    if not max_windows or n <= max_windows:
        return
    keep = np.linspace(0, n - 1, max_windows).round().astype(int)
    for ds in datasets:
        ds.starts = [ds.starts[i] for i in keep]
        ds.episode_of = [ds.episode_of[i] for i in keep]


def evaluate(model_dir: Path, data: Path, stride: int = 1, batch_size: int = 16,
             bf16: bool = False, device: str = "cpu", max_windows: int = 0,
             cache: Path | None = None, progress: bool = True) -> dict[str, Any]:
    """The ``eval`` object (docs/protocol.md) for ``model_dir`` on the episodes in ``data``."""
    from workstation.models.folder import CLM_FILE, load_clm, load_tfm

    dev = torch.device(device)
    tfm, scaler = load_tfm(model_dir)
    tfm = tfm.to(dev).eval()
    cfg = tfm.config
    fc = FrameCache.build(data, cache, progress=progress, truth=True)  # scored against the sim's truth
    ds = WindowDataset(fc, fc.episode_names, scaler, cfg.window, stride)
    _keep_evenly((ds,), max_windows)
    if len(ds) == 0:
        raise ValueError(f"{data}: no window of {cfg.window} frames (episodes too short?)")
    model_acc, base_acc = _Accumulator(cfg.horizon), _Accumulator(cfg.horizon)
    mean_acc = _Accumulator(cfg.horizon)
    loader = windows_loader(ds, batch_size, shuffle=False, seed=0)
    if progress:
        from tqdm import tqdm
        loader = tqdm(loader, desc="eval", unit="batch")
    c = cfg.context
    done, interrupted = 0, False
    try:
        with torch.no_grad():
            for frames, poses, _ in loader:
                with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
                    pred = tfm(frames[:, :c].to(dev), poses.to(dev))
                pred_np = pred.float().clamp(0.0, 1.0).cpu().numpy()  # (B, h, 3, H, W)
                target = frames[:, c:].numpy()
                model_acc.add(pred_np, target)
                last = np.repeat(frames[:, c - 1:c].numpy(), cfg.horizon, axis=1)
                base_acc.add(last, target)
                # the context's mean on the 8-bit grid: what averaging the camera's noise alone gives
                mean = np.round(frames[:, :c].numpy().mean(axis=1, keepdims=True) * 255.0) / 255.0
                mean_acc.add(np.repeat(mean, cfg.horizon, axis=1), target)
                done += len(frames)
    except KeyboardInterrupt:  # Ctrl-C: the windows scored so far are the result, marked so
        if not done:
            raise
        interrupted = True
    result: dict[str, Any] = {"frames": done * cfg.horizon, "horizon": cfg.horizon}
    if interrupted:
        result["interrupted"] = f"Ctrl-C after {done} of {len(ds)} windows"
    result.update(model_acc.summary())
    result["baseline_copy_last"] = base_acc.summary()
    result["baseline_context_mean"] = mean_acc.summary()
    clm_mae: float | None = None
    if (model_dir / CLM_FILE).exists():
        clm = load_clm(model_dir).to(dev).eval()
        rows, refs, s = clm_samples(fc, s_of=fc.s_true)
        if len(rows):
            errs = []
            with torch.no_grad():
                for i in range(0, len(rows), 512):
                    x = clm_diffs(fc, rows[i:i + 512], refs[i:i + 512]).to(dev)
                    errs.append(clm(x).float().cpu().numpy() - s[i:i + 512])
            clm_mae = float(np.abs(np.concatenate(errs)).mean())
    result["clm_location_mae"] = clm_mae
    return result


def compare_tfms(option_dir: Path, full_dir: Path, data: Path, stride: int = 4, batch_size: int = 16,
                 device: str = "cpu", max_windows: int = 0, cache: Path | None = None,
                 progress: bool = True) -> dict[str, Any]:
    """How far the TFM of ``option_dir`` (a smaller or cheaper one) is from the TFM of ``full_dir``
    on the same windows of ``data``, as the thesis chain uses them: both rollouts read by the full
    folder's CLM against each episode's no-contact reference (``s``), and the predicted images
    themselves. Both in fp32 eager. No ground truth is read: the full TFM is the reference.

    Returns ``s_abs_diff`` (mean |s_option - s_full| over windows and steps), ``s_abs_diff_max``,
    ``s_abs_diff_per_step``, ``copy_last_s_abs_diff`` (the same for the last context frame held:
    the scale of the difference), ``image_mae`` (mean |pred_option - pred_full|, images in [0, 1]),
    ``image_mae_per_step``, and each TFM's MAE against the recorded frames with copy-last's."""
    from workstation.models.folder import load_clm, load_tfm

    dev = torch.device(device)
    opt_tfm, opt_scaler = load_tfm(option_dir)
    full_tfm, full_scaler = load_tfm(full_dir)
    if (opt_tfm.config.context, opt_tfm.config.horizon) != (full_tfm.config.context, full_tfm.config.horizon):
        raise ValueError("the two TFMs must have the same context and horizon")
    clm = load_clm(full_dir).to(dev).eval()
    opt_tfm, full_tfm = opt_tfm.to(dev).eval(), full_tfm.to(dev).eval()
    cfg = full_tfm.config
    fc = FrameCache.build(data, cache, progress=progress)
    names = fc.episode_names
    ds_full = WindowDataset(fc, names, full_scaler, cfg.window, stride)
    ds_opt = WindowDataset(fc, names, opt_scaler, cfg.window, stride)  # same windows, its own scaling
    _keep_evenly((ds_full, ds_opt), max_windows)
    if len(ds_full) == 0:
        raise ValueError(f"{data}: no window of {cfg.window} frames (episodes too short?)")
    ref_row = {e.name: e.reference for e in fc.episodes}
    refs = np.array([ref_row[n] for n in ds_full.episode_of])
    c, h = cfg.context, cfg.horizon
    s_diff, img_diff, last_diff = [], [], []
    acc = {"option": _Accumulator(h), "full": _Accumulator(h), "copy_last": _Accumulator(h)}
    full_loader = windows_loader(ds_full, batch_size, shuffle=False, seed=0)
    opt_loader = windows_loader(ds_opt, batch_size, shuffle=False, seed=0)
    batches: Any = zip(full_loader, opt_loader, strict=True)
    if progress:
        from tqdm import tqdm
        batches = tqdm(batches, total=len(full_loader), desc="compare", unit="batch")
    done = 0
    with torch.no_grad():
        for (frames, poses_full, _), (_, poses_opt, _) in batches:
            n = len(frames)
            ref = torch.from_numpy(np.asarray(fc.frames[refs[done:done + n]], np.float32) / 255.0).to(dev)
            preds = {"full": full_tfm(frames[:, :c].to(dev), poses_full.to(dev)).float().clamp(0.0, 1.0),
                     "option": opt_tfm(frames[:, :c].to(dev), poses_opt.to(dev)).float().clamp(0.0, 1.0)}
            s = {}
            for key, p in preds.items():
                diff = (p - ref[:, None]).reshape(n * h, *p.shape[2:])
                s[key] = clm(diff).float().reshape(n, h).cpu().numpy()
            s_diff.append(np.abs(s["option"] - s["full"]))
            # What a TFM that predicts no change would differ by: the bar's scale.
            s_last = clm(frames[:, c - 1].to(dev) - ref).float().cpu().numpy()
            last_diff.append(np.abs(s_last[:, None] - s["full"]))
            img_diff.append((preds["option"] - preds["full"]).abs().mean(dim=(2, 3, 4)).cpu().numpy())
            target = frames[:, c:].numpy()
            for key, p in preds.items():
                acc[key].add(p.cpu().numpy(), target)
            acc["copy_last"].add(np.repeat(frames[:, c - 1:c].numpy(), h, axis=1), target)
            done += n
    sd, idf = np.concatenate(s_diff), np.concatenate(img_diff)  # (windows, h)
    return {"option": str(option_dir), "full": str(full_dir), "windows": done, "horizon": h,
            "s_abs_diff": float(sd.mean()), "s_abs_diff_max": float(sd.max()),
            "s_abs_diff_per_step": [float(v) for v in sd.mean(axis=0)],
            "copy_last_s_abs_diff": float(np.concatenate(last_diff).mean()),
            "image_mae": float(idf.mean()), "image_mae_per_step": [float(v) for v in idf.mean(axis=0)],
            "mae_vs_recorded": {k: a.summary()["mae"] for k, a in acc.items()},
            "mae_last_vs_recorded": {k: a.summary()["mae_last"] for k, a in acc.items()}}
