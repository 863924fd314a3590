"""Training the drift head (workstation/models/drift.py) into a model folder.

    tfm-workstation train drift --data data/sim-mix --val data/sim-eval-closed \\
        --out workstation/models/default --steps 3000

Every window of c + h frames whose c-th frame is in contact is a sample: the c context
frames and the episode's no-contact reference in, the true drifts s_{t+k} - s_t out (k =
1..h, plus the c - 1 past ones as an auxiliary target; a drift whose frame is out of contact
is masked). Adam with a cosine schedule, random batches from the decoded-frame cache.
The head is scored on ``--val`` (correlation and regression slope of predicted against true
drift at k = 1, 5, 10) and saved into the folder beside its TFM and CLM, whose context and
horizon it takes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from workstation.models.drift import DriftConfig, DriftHead


@dataclass(frozen=True)
class DriftTrainConfig:
    steps: int = 3000
    batch_size: int = 64
    lr: float = 1e-3
    seed: int = 0
    threads: int = 0  # 0: torch's default
    fp16_weights: bool = True

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1 or not self.lr > 0 or self.threads < 0:
            raise ValueError("steps and batch_size must be >= 1, lr > 0, threads >= 0")


@dataclass
class Windows:
    cache: Any  # FrameCache
    starts: np.ndarray  # first row of each window
    refs: np.ndarray  # the no-contact reference row of each window's episode


def contact_windows(data: Path, context: int, horizon: int, stride: int) -> Windows:
    """Windows of ``data`` whose c-th frame is in contact (ground truth known)."""
    from workstation.data.dataset import FrameCache

    fc = FrameCache.build(data, None, progress=False)
    starts, refs = [], []
    for e in fc.episodes:
        for k in range(0, e.count - (context + horizon) + 1, stride):
            row = e.start + k
            if np.isfinite(fc.s_true[row + context - 1]):
                starts.append(row)
                refs.append(e.reference)
    if not starts:
        raise ValueError(f"{data}: no window in contact with a known stem location (ground truth needed)")
    return Windows(fc, np.asarray(starts), np.asarray(refs))


def batch(w: Windows, pick: np.ndarray, cfg: DriftConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(frames (B, c, 3, H, W), reference (B, 3, H, W), scaled target (B, h + c - 1), NaN = masked)."""
    c, h = cfg.context, cfg.horizon
    idx = w.starts[pick][:, None] + np.arange(c + h)[None]
    frames = torch.from_numpy(np.asarray(w.cache.frames[idx[:, :c]], np.float32) / np.float32(255.0))
    ref = torch.from_numpy(np.asarray(w.cache.frames[w.refs[pick]], np.float32) / np.float32(255.0))
    s = np.asarray(w.cache.s_true[idx], np.float64)
    now = s[:, c - 1:c]
    target = np.concatenate([s[:, c:] - now, s[:, :c - 1] - now], 1) * cfg.output_scale
    return frames, ref, torch.from_numpy(target.astype(np.float32))


def score(head: DriftHead, w: Windows) -> dict[str, dict[str, float]]:
    """Predicted against true drift at k = 1, 5, 10: correlation, slope, mean |true|, mean |error|."""
    cfg = head.config
    preds, truths = [], []
    with torch.no_grad():
        for i in range(0, len(w.starts), 256):
            frames, ref, target = batch(w, np.arange(i, min(i + 256, len(w.starts))), cfg)
            preds.append(head.drift(frames, ref).numpy())
            truths.append(target.numpy()[:, :cfg.horizon] / cfg.output_scale)
    pr, tr = np.concatenate(preds), np.concatenate(truths)
    out: dict[str, dict[str, float]] = {}
    for k in (1, 5, 10):
        if k > cfg.horizon:
            continue
        ok = np.isfinite(tr[:, k - 1])
        a, b = pr[ok, k - 1], tr[ok, k - 1]
        if len(a) < 3 or float(np.std(a)) == 0.0 or float(np.std(b)) == 0.0:
            out[str(k)] = {"corr": float("nan"), "slope": float("nan"), "true_abs": float(np.abs(b).mean()),
                           "abs_error": float(np.abs(a - b).mean())}
            continue
        out[str(k)] = {"corr": float(np.corrcoef(a, b)[0, 1]), "slope": float(np.polyfit(b, a, 1)[0]),
                       "true_abs": float(np.abs(b).mean()), "abs_error": float(np.abs(a - b).mean())}
    return out


def train_drift(data: Path, val: Path, out: Path, cfg: DriftTrainConfig,
                log: Any = print) -> dict[str, Any]:
    """Train a drift head on ``data``, score it on ``val``, save it into the model folder ``out``."""
    from workstation.models.folder import load_model_folder, save_model_folder

    if Path(val).resolve() == Path(data).resolve():
        raise ValueError("the validation folder must not be the training folder")
    bundle = load_model_folder(out)
    dcfg = DriftConfig(context=bundle.tfm_config.context, horizon=bundle.tfm_config.horizon,
                       image_size=bundle.tfm_config.image_size)
    torch.manual_seed(cfg.seed)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    train_w = contact_windows(data, dcfg.context, dcfg.horizon, 1)
    val_w = contact_windows(val, dcfg.context, dcfg.horizon, 3)
    log(f"drift head: {len(train_w.starts)} training windows ({data}), "
        f"{len(val_w.starts)} validation ({val})")
    head = DriftHead(dcfg)
    opt = torch.optim.Adam(head.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps)
    rng = np.random.default_rng(cfg.seed)
    t0 = time.perf_counter()
    losses = []
    head.train()
    for step in range(1, cfg.steps + 1):
        frames, ref, target = batch(train_w, rng.integers(0, len(train_w.starts), cfg.batch_size), dcfg)
        mask = torch.isfinite(target)
        loss = ((head(frames, ref) - torch.nan_to_num(target)) ** 2 * mask).sum() / mask.sum().clamp(min=1)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.item()))
        if step % 250 == 0 or step == cfg.steps:
            log(f"step {step}: loss {np.mean(losses[-250:]):.4f} ({time.perf_counter() - t0:.0f} s)")
    head.eval()
    report = score(head, val_w)
    record = {"data": str(data), "val": str(val), "steps": cfg.steps, "batch_size": cfg.batch_size,
              "lr": cfg.lr, "seed": cfg.seed, "seconds": round(time.perf_counter() - t0, 1),
              "first_loss": float(np.mean(losses[:10])), "final_loss": float(np.mean(losses[-250:])),
              "val_scores": report}
    meta = dict(bundle.meta or {})
    meta["drift"] = record
    save_model_folder(out, drift=head, half=cfg.fp16_weights, meta=meta)
    return record
