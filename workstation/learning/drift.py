"""Training the drift head (workstation/models/drift.py) into a model folder.

    tfm-workstation train drift --data data/sim-mix --val data/sim-eval-closed \\
        --calibration data/rig-calib --out runs/m1 --steps 3000

Every window of c + h frames whose c-th frame is in contact is a sample: the c context
frames and the episode's no-contact reference in, the drifts s_{t+k} - s_t out (k =
1..h, plus the c - 1 past ones as an auxiliary target; a drift whose frame is out of contact
is masked). The locations s are what a rig has (``--labels clm``, the default): the CLM's
readings of the recorded pushes, and with ``--calibration DIR`` the calibration set's rig
labels (its slides at known speeds and its held presses, from the robot's kinematics). The
simulator's true stem locations are read only with ``--labels sim-truth``, an ablation,
recorded as such in the manifest. Adam with a cosine schedule, random batches from the
decoded-frame cache. The head is scored on ``--val`` (correlation and regression slope of
predicted against labelled drift at k = 1, 5, 10, on the same labels) and saved into the
folder beside its TFM and CLM, whose context and horizon it takes.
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


#: Where the drift targets come from: the CLM's own readings (a rig signal, the default) or the
#: simulator's ground truth (an ablation only: no rig has it).
LABELS = ("clm", "sim-truth")


@dataclass
class Windows:
    cache: Any  # FrameCache
    starts: np.ndarray  # first row of each window
    refs: np.ndarray  # the no-contact reference row of each window's episode
    s: np.ndarray  # the stem location per cache row the targets are made of (NaN: unknown)
    source: str = ""

    @property
    def labelled(self) -> int:
        """Frames with a location (of ``len(s)``)."""
        return int(np.isfinite(self.s).sum())


def windows_of(fc: Any, s: np.ndarray, context: int, horizon: int, stride: int, source: str) -> Windows:
    """Windows of ``fc`` whose c-th frame has a location in ``s``."""
    starts, refs = [], []
    for e in fc.episodes:
        for k in range(0, e.count - (context + horizon) + 1, stride):
            row = e.start + k
            if np.isfinite(s[row + context - 1]):
                starts.append(row)
                refs.append(e.reference)
    return Windows(fc, np.asarray(starts, int), np.asarray(refs, int), s, source)


@dataclass(frozen=True)
class LabelMask:
    """Which push frames the CLM labels: those whose contact score on the model image (its largest
    ``top_fraction`` of pixels) is at least ``on_score`` (:func:`image_contact`). None: the
    ``[contact]`` dataclass default, which the shipped drift head was trained with."""

    top_fraction: float | None = None
    on_score: float | None = None

    def __post_init__(self) -> None:
        if self.top_fraction is not None and not 0.0 < self.top_fraction <= 1.0:
            raise ValueError(f"the label mask's top_fraction must be in (0, 1], got {self.top_fraction}")
        if self.on_score is not None and not self.on_score > 0.0:
            raise ValueError(f"the label mask's on_score must be > 0, got {self.on_score}")


def clm_readings(fc: Any, clm: Any, mask: LabelMask | None = None) -> np.ndarray:
    """The CLM's location of every frame the image puts in contact (NaN elsewhere): what a rig reads."""
    from workstation.data.dataset import image_contact
    from workstation.learning.train import clm_diffs

    out = np.full(len(fc.frames), np.nan, np.float64)
    refs = np.zeros(len(fc.frames), int)
    for e in fc.episodes:
        refs[e.start:e.start + e.count] = e.reference
    mask = mask or LabelMask()
    rows = np.flatnonzero(image_contact(fc, top_fraction=mask.top_fraction, on_score=mask.on_score))
    clm = clm.float().eval()
    with torch.no_grad():  # the CLM reads only the frames the mask keeps
        for i in range(0, len(rows), 512):
            r = rows[i:i + 512]
            out[r] = clm(clm_diffs(fc, r, refs[r])).float().numpy()
    return out


def label_windows(data: Path, labels: str, clm: Any, context: int, horizon: int, stride: int,
                  mask: LabelMask | None = None) -> Windows:
    """Windows of recorded pushes in ``data``, labelled by the CLM on the frames ``mask`` keeps
    (or, as an ablation, by the truth)."""
    from workstation.data.dataset import FrameCache

    if labels not in LABELS:
        raise ValueError(f"labels must be one of {LABELS}, got {labels!r}")
    fc = FrameCache.build(data, None, progress=False, truth=labels == "sim-truth")
    s = np.asarray(fc.s_true, np.float64) if labels == "sim-truth" else clm_readings(fc, clm, mask)
    w = windows_of(fc, s, context, horizon, stride, f"{data} ({labels})")
    if not len(w.starts):
        raise ValueError(f"{data}: no window in contact with a known stem location ({labels} labels)")
    return w


def calibration_windows(data: Path, context: int, horizon: int, stride: int) -> Windows:
    """Windows of a calibration set (``tfm-workstation calibrate``) by its rig labels: the
    slides' motion and the presses' stillness, both from the robot's kinematics."""
    from workstation.data.dataset import FrameCache

    fc = FrameCache.build(data, None, progress=False)
    w = windows_of(fc, np.asarray(fc.label_s, np.float64), context, horizon, stride, f"{data} (rig labels)")
    if not len(w.starts):
        raise ValueError(f"{data}: no window with rig labels (labels.rec); record it with "
                         "tfm-workstation calibrate")
    return w


def batch(w: Windows, pick: np.ndarray, cfg: DriftConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(frames (B, c, 3, H, W), reference (B, 3, H, W), scaled target (B, h + c - 1), NaN = masked)."""
    c, h = cfg.context, cfg.horizon
    idx = w.starts[pick][:, None] + np.arange(c + h)[None]
    frames = torch.from_numpy(np.asarray(w.cache.frames[idx[:, :c]], np.float32) / np.float32(255.0))
    ref = torch.from_numpy(np.asarray(w.cache.frames[w.refs[pick]], np.float32) / np.float32(255.0))
    s = np.asarray(w.s[idx], np.float64)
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


def train_drift(data: Path, val: Path, out: Path, cfg: DriftTrainConfig, log: Any = print,
                labels: str = "clm", calibration: Path | None = None,
                clm_from: Path | None = None, mask: LabelMask | None = None) -> dict[str, Any]:
    """Train a drift head on ``data``, score it on ``val``, save it into the model folder ``out``.

    ``labels="clm"`` (the default) labels the pushes with the CLM of ``out`` (or of the model
    folder ``clm_from``: its readings of every frame the image puts in contact), and
    ``calibration`` adds a calibration set's slides and presses by their rig labels;
    ``"sim-truth"`` is the ablation that reads the simulator's stem locations instead, recorded
    as such in the manifest. ``val`` is scored on the same labels as the training data.
    ``mask`` picks the push frames the CLM labels (:class:`LabelMask`); the log and the manifest
    say how many it kept.
    """
    from workstation.models.folder import load_model_folder, save_model_folder

    if Path(val).resolve() == Path(data).resolve():
        raise ValueError("the validation folder must not be the training folder")
    bundle = load_model_folder(out)
    dcfg = DriftConfig(context=bundle.tfm_config.context, horizon=bundle.tfm_config.horizon,
                       image_size=bundle.tfm_config.image_size)
    clm = bundle.clm
    if labels == "clm" and clm_from is not None:
        from workstation.models.folder import load_clm

        clm = load_clm(clm_from)
    if labels == "clm" and clm is None:
        raise ValueError(f"{out}: no CLM to label the pushes with (train clm first, or --labels sim-truth)")
    torch.manual_seed(cfg.seed)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    mask = mask or LabelMask()
    sources = [label_windows(data, labels, clm, dcfg.context, dcfg.horizon, 1, mask)]
    pushes = sources[0]
    how = (f"; contact mask top_fraction {mask.top_fraction or 'default'}, "
           f"on_score {mask.on_score or 'default'}") if labels == "clm" else ""
    log(f"drift head: {pushes.labelled} of {len(pushes.s)} push frames labelled ({labels}{how})")
    if calibration is not None:
        sources.append(calibration_windows(calibration, dcfg.context, dcfg.horizon, 1))
    else:
        log("drift head: no --calibration set: no slide at a known speed among the samples")
    val_w = label_windows(val, labels, clm, dcfg.context, dcfg.horizon, 3, mask)
    log("drift head: " + ", ".join(f"{len(w.starts)} windows of {w.source}" for w in sources)
        + f"; {len(val_w.starts)} validation windows of {val_w.source}")
    head, losses, seconds = _fit(sources, dcfg, cfg, log)
    report = score(head, val_w)
    record = {"data": str(data), "val": str(val), "labels": labels,
              "clm": str(clm_from or out) if labels == "clm" else None,
              "calibration": str(calibration) if calibration is not None else None,
              "windows": {w.source: len(w.starts) for w in sources},
              "label_mask": {"top_fraction": mask.top_fraction, "on_score": mask.on_score,
                             "push_frames_labelled": pushes.labelled, "push_frames": len(pushes.s)},
              "steps": cfg.steps, "batch_size": cfg.batch_size,
              "lr": cfg.lr, "seed": cfg.seed, "seconds": seconds,
              "first_loss": float(np.mean(losses[:10])), "final_loss": float(np.mean(losses[-250:])),
              "val_scores": report}
    meta = dict(bundle.meta or {})
    meta["drift"] = record
    save_model_folder(out, drift=head, half=cfg.fp16_weights, meta=meta)
    return record


def _fit(sources: list[Windows], dcfg: DriftConfig, cfg: DriftTrainConfig,
         log: Any) -> tuple[DriftHead, list[float], float]:
    """Adam with a cosine schedule; each batch from one source, drawn in proportion to its size."""
    head = DriftHead(dcfg)
    opt = torch.optim.Adam(head.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps)
    rng = np.random.default_rng(cfg.seed)
    sizes = np.array([len(w.starts) for w in sources], float)
    t0 = time.perf_counter()
    losses: list[float] = []
    head.train()
    for step in range(1, cfg.steps + 1):
        w = sources[int(rng.choice(len(sources), p=sizes / sizes.sum()))]
        frames, ref, target = batch(w, rng.integers(0, len(w.starts), cfg.batch_size), dcfg)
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
    return head, losses, round(time.perf_counter() - t0, 1)
