"""Training loops for the TFM (thesis 5.x recipe) and the CLM (thesis 4.3).

TFM: L1 loss between the h predicted frames and the true ones, Adam (lr 1e-4),
gradient-norm clipping, validation every epoch on held-out *episodes*, the best
epoch by validation loss kept as ``tfm.pt``, and a resumable training state
(``tfm.train_state.pt``: weights, optimiser, epoch, history) written after every
epoch. The rollout is autoregressive after the context, as at inference.

CLM: regression of the stem location s from (frame - no-contact reference) on
the calibration set's rig labels (``labels.rec``: robot kinematics), MSE loss, Adam, same
checkpointing. Neither reads the simulator's ground truth: the cache they train from is
built without it (``FrameCache.build``; reading ``s_true`` there raises).

Both write ``training.json`` (one section per model) and a loss-curve PNG.
"""

from __future__ import annotations

import json
import logging
import math
import os
import random
import subprocess
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from workstation.data.dataset import FrameCache, WindowDataset, fit_scaler, split_episodes, windows_loader
from workstation.models.folder import save_model_folder
from workstation.models.tfm import OUTPUTS, TFM, zero_conv

log = logging.getLogger(__name__)

MODELS = ("tfm", "clm")


@dataclass(frozen=True)
class TrainConfig:
    model: str  # "tfm" or "clm"
    epochs: int = 10  # total epochs (a resumed run continues up to this count)
    batch_size: int = 8  # windows (TFM) or images (CLM) per step
    lr: float = 1e-4  # Adam learning rate (thesis: 1e-4)
    clip_norm: float = 1.0  # gradient-norm clipping threshold
    seed: int = 0  # fixes the episode split, weight init and shuffling
    val_fraction: float = 0.1  # share of episodes (TFM) / images (CLM) held out for validation
    stride: int = 4  # frames between the starts of consecutive windows (TFM)
    contact_only: bool = False  # TFM: keep only windows with a frame in contact (needs ground truth)
    max_train_windows: int = 0  # TFM: windows per epoch, drawn afresh each epoch from the pool (0: all)
    max_val_windows: int = 0  # TFM: evenly spaced subset of the validation windows (0: all)
    identity_skip_init: bool = True  # TFM: start the skip conv as a pass-through of the current frame
    output: str = "thesis"  # TFM output stage: "thesis" (tanh skip; recipe step 1) or "warp" (models/tfm.py)
    init_from: str = ""  # TFM: model folder whose weights start this run (fine-tuning); "" = fresh init
    warmup_epochs: int = 0  # TFM: first epochs train a short rollout (cheaper steps: reconstruction first)
    warmup_horizon: int = 1  # TFM: predicted frames per window during the warm-up epochs
    bf16: bool = False  # bf16 autocast (CPU with AMX or GPU): ~3x faster here
    device: str = "auto"  # auto (cuda if available) | cpu | cuda
    threads: int = 0  # torch CPU threads (0: all cores)
    teacher_forcing: bool = False  # TFM: feed true frames after the context too
    fp16_weights: bool = True  # store the kept weights as fp16 (half the size)
    progress: bool = True  # tqdm bars

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"model must be one of {MODELS}, got {self.model!r}")
        if self.epochs < 1 or self.batch_size < 1 or self.stride < 1:
            raise ValueError("epochs, batch_size and stride must be >= 1")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr must be a positive number, got {self.lr}")
        if not self.clip_norm > 0:
            raise ValueError(f"clip_norm must be > 0, got {self.clip_norm}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"device must be auto, cpu or cuda, got {self.device!r}")
        if self.warmup_epochs < 0 or self.warmup_horizon < 1:
            raise ValueError("warmup_epochs must be >= 0 and warmup_horizon >= 1")
        if self.max_train_windows < 0 or self.max_val_windows < 0 or self.threads < 0:
            raise ValueError("max_train_windows, max_val_windows and threads must be >= 0")
        if self.output not in OUTPUTS:
            raise ValueError(f"output must be one of {OUTPUTS}, got {self.output!r}")


@dataclass
class History:
    epochs: list[dict[str, float]] = field(default_factory=list)
    best_val: float = math.inf
    best_epoch: int = 0
    wall_s: float = 0.0


def git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda but torch.cuda.is_available() is False")
    return torch.device(name)


def _autocast(device: torch.device, bf16: bool) -> Any:
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _cpu_copy(model: Any) -> Any:
    import copy

    return copy.deepcopy(model).to("cpu").eval()


def _save_state(path: Path, model: nn.Module, opt: torch.optim.Optimizer, epoch: int,
                history: History) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"epoch": epoch, "model": model.state_dict(), "optimizer": opt.state_dict(),
                "history": {"epochs": history.epochs, "best_val": history.best_val,
                            "best_epoch": history.best_epoch, "wall_s": history.wall_s}}, tmp)
    os.replace(tmp, path)


def _load_state(path: Path, model: nn.Module, opt: torch.optim.Optimizer) -> tuple[int, History]:
    state = torch.load(path, map_location="cpu", weights_only=True)
    model.load_state_dict(state["model"])
    opt.load_state_dict(state["optimizer"])
    # The optimiser's moments carry on; the learning rate is this run's (a schedule by resuming).
    lr = opt.defaults["lr"]
    for group in opt.param_groups:
        group["lr"] = lr
    h = state["history"]
    return int(state["epoch"]), History(epochs=list(h["epochs"]), best_val=float(h["best_val"]),
                                        best_epoch=int(h["best_epoch"]), wall_s=float(h["wall_s"]))


def _optimizer_and_resume(model: nn.Module, lr: float, state_path: Path,
                          resume: bool) -> tuple[torch.optim.Optimizer, int, History]:
    """Adam over ``model``; with ``resume``, model, moments and history from ``state_path``."""
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    if resume and state_path.exists():
        start_epoch, history = _load_state(state_path, model, opt)
        log.info("resumed from %s after epoch %d (best val %.5f)", state_path, start_epoch,
                 history.best_val)
        return opt, start_epoch, history
    return opt, 0, History()


def plot_loss_curve(path: Path, history: History, title: str, baseline: float | None = None) -> None:
    """Train and validation loss per epoch; ``baseline``: copy-last's validation loss, as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [e["epoch"] for e in history.epochs]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    ax.plot(ep, [e["train_loss"] for e in history.epochs], "o-", label="train")
    ax.plot(ep, [e["val_loss"] for e in history.epochs], "s-", label="validation")
    if history.best_epoch:
        ax.axvline(history.best_epoch, color="grey", ls=":", label=f"best (epoch {history.best_epoch})")
    if baseline is not None:
        ax.axhline(baseline, color="tab:red", ls="--", label="copy-last frame (validation)")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def update_training_json(out: Path, model: str, record: dict[str, Any]) -> None:
    path = out / "training.json"
    doc: dict[str, Any] = {}
    if path.exists():
        try:
            doc = json.loads(path.read_text())
        except json.JSONDecodeError:
            doc = {}
    doc[model] = record
    tmp = path.with_name("training.json.tmp")
    tmp.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, path)


def _bar(it: Iterable[Any], enabled: bool, **kw: Any) -> Any:
    if not enabled:
        return it
    from tqdm import tqdm
    return tqdm(it, **kw)


# ---------------------------------------------------------------------------------------------- TFM


#: Gain of the pass-through: tanh(1.35 x) ~ x on the dark membrane (x ~ -0.78 in [-1, 1]).
SKIP_IDENTITY_GAIN = 1.35


def init_skip_identity(tfm: nn.Module) -> None:
    """Start the output skip conv as (nearly) a copy of the iteration's input frame.

    The skip conv sees (decoded, current frame); with its centre tap on the
    frame's own channel the untrained model already predicts "copy last", so
    the little compute a CPU run has goes into learning the changes rather than
    into learning to draw the membrane from grey.
    """
    conv = tfm.skip
    assert isinstance(conv, nn.Conv2d)
    with torch.no_grad():
        conv.weight.zero_()  # the decoded part joins in as soon as its weights leave zero
        c = conv.out_channels
        k = conv.kernel_size[0] // 2
        for ch in range(c):
            conv.weight[ch, c + ch, k, k] = SKIP_IDENTITY_GAIN
        if conv.bias is not None:
            conv.bias.zero_()


def init_from_folder(tfm: TFM, folder: Path) -> str:
    """Start ``tfm`` from the TFM weights of the model folder ``folder``; returns its digest.

    The architectures must match except for the output stage. Going from the thesis's
    output to the warp one keeps every weight but the skip conv's, which starts
    at zero, and the warp head (new, zero): the model starts as "copy the last frame", and a
    trained thesis model's encoder, ConvLSTMs and decoder carry over.
    """
    import hashlib
    from dataclasses import replace as dc_replace

    from workstation.models.folder import TFM_FILE, ModelFolderError, load_tfm

    try:
        src, _ = load_tfm(folder)
        digest = hashlib.sha256((folder / TFM_FILE).read_bytes()).hexdigest()
    except (ModelFolderError, OSError) as exc:
        raise ValueError(f"--init-from {folder}: {exc}") from None
    mine = tfm.config
    if dc_replace(src.config, output=mine.output) != mine:
        raise ValueError(f"--init-from {folder}: its TFM config {src.config.to_dict()} does not match "
                         f"this run's {mine.to_dict()}")
    missing, unexpected = tfm.load_state_dict({k: v.float() for k, v in src.state_dict().items()},
                                              strict=False)
    if unexpected or any(not k.startswith("warp.") for k in missing):
        raise ValueError(f"--init-from {folder}: weights do not fit (missing {missing}, unexpected "
                         f"{unexpected})")
    if src.config.output == "thesis" and mine.output != "thesis":
        zero_conv(tfm.skip)  # a change of zero: the new output stage starts as "copy last"
    if mine.output == "denoise":
        tfm.zero_skip_image_channels()  # held at zero from here on (models/tfm.py)
    return digest


def tfm_step_loss(tfm: nn.Module, frames: Tensor, poses: Tensor, context: int,
                  teacher_forcing: bool) -> Tensor:
    """L1 between the predictions of frames c.. and those frames; frames (B, c+h, 3, H, W)."""
    pred = tfm(frames, poses, teacher_forcing=teacher_forcing)  # (B, h, 3, H, W)
    return torch.nn.functional.l1_loss(pred.float(), frames[:, context:])


def _run_epoch(step: Callable[[Any], Tensor], loader: Any, train: bool, model: nn.Module,
               opt: torch.optim.Optimizer | None, clip: float, bar: bool, desc: str) -> float:
    model.train(train)
    total, count = 0.0, 0
    pbar = _bar(loader, bar, desc=desc, unit="batch", leave=False)
    with torch.set_grad_enabled(train):
        for batch in pbar:
            loss = step(batch)
            if train:
                assert opt is not None
                opt.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(model.parameters(), clip)
                opt.step()
            n = int(batch[0].shape[0])
            total += float(loss.detach()) * n
            count += n
            if bar:
                pbar.set_postfix(loss=f"{total / max(count, 1):.4f}")
    return total / max(count, 1)


def train(data: Path, out: Path, cfg: TrainConfig, resume: bool = False,
          cache: Path | None = None, model_config: dict[str, Any] | None = None) -> dict[str, Any]:
    """Train ``cfg.model`` on the episodes in ``data`` into the model folder ``out``.

    ``model_config`` overrides the architecture's defaults (TFMConfig / CLMConfig fields),
    for small models in tests and the smaller TFM option (`train tfm --enc-channels`); the
    shipped models use the thesis's.
    """
    out.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = pick_device(cfg.device)
    seed_everything(cfg.seed)
    fc = FrameCache.build(data, cache, progress=cfg.progress)
    if cfg.model == "tfm":
        return _train_tfm(fc, data, out, cfg, device, resume, model_config or {})
    return _train_clm(fc, data, out, cfg, device, resume, model_config or {})


def _finish(out: Path, cfg: TrainConfig, history: History, data: Path, extra: dict[str, Any],
            device: torch.device) -> dict[str, Any]:
    n = len(history.epochs)
    train_epochs = [e for e in history.epochs if "epoch_s" in e]
    record = {
        "model": cfg.model,
        "data": str(data),
        "data_seed": cfg.seed,
        "code_commit": git_commit(),
        "config": asdict(cfg),
        "device": str(device),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "epochs": n,
        "best_epoch": history.best_epoch,
        "best_val_loss": history.best_val,
        "wall_s": history.wall_s,
        "seconds_per_epoch": (sum(e["epoch_s"] for e in train_epochs) / len(train_epochs))
        if train_epochs else None,
        "final": history.epochs[-1] if history.epochs else {},
        "history": history.epochs,
        **extra,
    }
    update_training_json(out, cfg.model, record)
    plot_loss_curve(out / f"loss_curve_{cfg.model}.png", history,
                    f"{cfg.model.upper()} ({'L1' if cfg.model == 'tfm' else 'MSE'} loss)",
                    extra.get("val_copy_last_l1"))
    return record


def _tfm_windows(fc: FrameCache, data: Path, cfg: TrainConfig, window: int, split: Any,
                 scaler: Any) -> tuple[WindowDataset, WindowDataset]:
    """The training and validation windows (the latter an evenly spaced subset when capped)."""
    train_ds = WindowDataset(fc, split.train, scaler, window, cfg.stride, cfg.contact_only)
    val_ds = WindowDataset(fc, split.val, scaler, window, cfg.stride, cfg.contact_only)
    if cfg.max_val_windows and len(val_ds) > cfg.max_val_windows:
        keep = np.linspace(0, len(val_ds) - 1, cfg.max_val_windows).round().astype(int)
        val_ds.starts = [val_ds.starts[i] for i in keep]
    if len(train_ds) == 0 or len(val_ds) == 0:
        raise ValueError(f"{data}: {len(train_ds)} training and {len(val_ds)} validation windows; "
                         "record more or longer episodes, or lower --stride")
    return train_ds, val_ds


def _tfm_model(tcfg: Any, cfg: TrainConfig) -> tuple[TFM, str | None]:
    """A fresh TFM, started from --init-from's weights or with the identity skip; the start's digest."""
    model = TFM(tcfg)
    if cfg.init_from:
        return model, init_from_folder(model, Path(cfg.init_from))
    if cfg.identity_skip_init and tcfg.output == "thesis":
        init_skip_identity(model)
    return model, None


def _tfm_steps(model: TFM, tcfg: Any, cfg: TrainConfig, device: torch.device,
               current: dict[str, int]) -> tuple[Callable[[Any], Tensor], Callable[[Any], Tensor]]:
    """The training and validation losses of one batch; ``current["epoch"]`` picks the warm-up."""

    def step(batch: Any) -> Tensor:
        frames, poses, _ = batch
        # Warm-up: the horizon does not change the weights, only how far the rollout runs,
        # so a short rollout trains the same model at a fraction of the cost per window.
        h = cfg.warmup_horizon if current["epoch"] <= cfg.warmup_epochs else tcfg.horizon
        h = min(h, tcfg.horizon)
        model.config = replace(tcfg, horizon=h)
        n = tcfg.context + h
        frames, poses = frames[:, :n].to(device), poses[:, :n].to(device)
        try:
            with _autocast(device, cfg.bf16):
                return tfm_step_loss(model, frames, poses, tcfg.context, cfg.teacher_forcing)
        finally:
            model.config = tcfg

    def val_step(batch: Any) -> Tensor:
        frames, poses, _ = batch
        frames, poses = frames.to(device), poses.to(device)
        with _autocast(device, cfg.bf16):
            return tfm_step_loss(model, frames, poses, tcfg.context, False)

    return step, val_step


def _copy_last_l1(val_ds: WindowDataset, cfg: TrainConfig, model: nn.Module, context: int) -> float:
    """The bar to clear: the last context frame repeated, scored like the model."""

    def copy_last_step(batch: Any) -> Tensor:
        frames = batch[0]
        target = frames[:, context:]
        return torch.nn.functional.l1_loss(frames[:, context - 1:context].expand_as(target), target)

    return _run_epoch(copy_last_step, windows_loader(val_ds, cfg.batch_size, False, 0), False, model,
                      None, cfg.clip_norm, False, "copy-last")


def _train_tfm(fc: FrameCache, data: Path, out: Path, cfg: TrainConfig, device: torch.device,
               resume: bool, model_config: dict[str, Any]) -> dict[str, Any]:
    from workstation.models.tfm import TFMConfig

    split = split_episodes(fc.episode_names, cfg.seed, cfg.val_fraction)
    scaler = fit_scaler(fc, split.train)
    tcfg = TFMConfig.from_dict(model_config) if model_config else TFMConfig()
    if "output" not in model_config:
        tcfg = replace(tcfg, output=cfg.output)
    train_ds, val_ds = _tfm_windows(fc, data, cfg, tcfg.window, split, scaler)
    pool = list(train_ds.starts)
    log.info("TFM: %d train windows (%d episodes), %d val windows (%d episodes), device %s, bf16 %s",
             len(train_ds), len(split.train), len(val_ds), len(split.val), device, cfg.bf16)
    model, init_digest = _tfm_model(tcfg, cfg)
    model = model.to(device)
    state_path = out / "tfm.train_state.pt"
    opt, start_epoch, history = _optimizer_and_resume(model, cfg.lr, state_path, resume)

    current = {"epoch": start_epoch}
    step, val_step = _tfm_steps(model, tcfg, cfg, device, current)
    val_copy_last = _copy_last_l1(val_ds, cfg, model, tcfg.context)
    log.info("copy-last baseline on the validation windows: L1 %.5f", val_copy_last)
    sizes = {"split": split.to_json(), "val_copy_last_l1": val_copy_last,
             "train_windows": min(len(pool), cfg.max_train_windows or len(pool)),
             "train_pool_windows": len(pool), "val_windows": len(val_ds),
             "init_from": {"folder": cfg.init_from, "digest": init_digest} if cfg.init_from else None}
    def validate(label: str, progress: bool) -> float:
        return _run_epoch(val_step, windows_loader(val_ds, cfg.batch_size, False, 0), False, model,
                          None, cfg.clip_norm, progress, label)

    if start_epoch == 0 and tcfg.output != "thesis":
        # The start is a candidate too: the warp and denoise stages start as a baseline (copy-last,
        # the rounded context mean), and a run that only gets worse keeps it, as "best epoch 0".
        val_start = validate("val 0", False)
        sizes["val_l1_at_start"] = val_start
        log.info("epoch 0 (the start): val L1 %.5f (copy-last %.5f)", val_start, val_copy_last)
        if math.isfinite(val_start):
            history.best_val, history.best_epoch = val_start, 0
            save_model_folder(out, tfm=_cpu_copy(model), scaler=scaler, half=cfg.fp16_weights)
    for epoch in _bar(range(start_epoch + 1, cfg.epochs + 1), cfg.progress, desc="TFM epochs",
                      unit="epoch", initial=start_epoch, total=cfg.epochs):
        t0 = time.monotonic()
        current["epoch"] = epoch
        if cfg.max_train_windows and len(pool) > cfg.max_train_windows:
            # A fresh draw from the whole pool each epoch: more variety for the same compute.
            draw = random.Random(cfg.seed * 1000 + epoch)
            train_ds.starts = sorted(draw.sample(pool, cfg.max_train_windows))
        loader = windows_loader(train_ds, cfg.batch_size, shuffle=True, seed=cfg.seed * 1000 + epoch)
        train_loss = _run_epoch(step, loader, True, model, opt, cfg.clip_norm, cfg.progress, f"train {epoch}")
        t1 = time.monotonic()
        val_loss = validate(f"val {epoch}", cfg.progress)
        t2 = time.monotonic()
        history.wall_s += t2 - t0
        history.epochs.append({"epoch": epoch, "train_loss": train_loss, "val_loss": val_loss,
                               "epoch_s": t1 - t0, "val_s": t2 - t1})
        if val_loss < history.best_val:
            history.best_val, history.best_epoch = val_loss, epoch
            save_model_folder(out, tfm=_cpu_copy(model), scaler=scaler, half=cfg.fp16_weights)
        _save_state(state_path, model, opt, epoch, history)
        log.info("epoch %d: train L1 %.5f, val L1 %.5f (copy-last %.5f), %.0f s train + %.0f s val", epoch,
                 train_loss, val_loss, val_copy_last, t1 - t0, t2 - t1)
        _finish(out, cfg, history, data, sizes, device)
    return _finish(out, cfg, history, data, sizes, device)


# ---------------------------------------------------------------------------------------------- CLM


def clm_samples(fc: FrameCache, episodes: Iterable[str] | None = None,
                s_of: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows in contact with a known s, their episode's reference row, and s.

    ``s_of``: the per-row locations to use; by default the rig's labels (``labels.rec``: the
    calibration's robot kinematics), never the simulator's truth (``eval`` passes that itself).
    """
    rows, refs, s = [], [], []
    names = set(episodes) if episodes is not None else None
    source = fc.label_s if s_of is None else s_of
    for e in fc.episodes:
        if names is not None and e.name not in names:
            continue
        r = np.arange(e.start, e.start + e.count)
        ok = np.isfinite(source[r])
        rows.append(r[ok])
        refs.append(np.full(int(ok.sum()), e.reference))
        s.append(source[r][ok])
    if not rows:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0, np.float32)
    return np.concatenate(rows), np.concatenate(refs), np.concatenate(s).astype(np.float32)


def clm_diffs(fc: FrameCache, rows: np.ndarray, refs: np.ndarray) -> Tensor:
    """(N, 3, 64, 64) float32 frame - reference, both in [0, 1]."""
    cur = np.asarray(fc.frames[rows], np.float32) / 255.0
    ref = np.asarray(fc.frames[refs], np.float32) / 255.0
    return torch.from_numpy(cur - ref)


def _train_clm(fc: FrameCache, data: Path, out: Path, cfg: TrainConfig, device: torch.device,
               resume: bool, model_config: dict[str, Any]) -> dict[str, Any]:
    from workstation.models.clm import CLM, CLMConfig

    rows, refs, s = clm_samples(fc)
    if len(rows) < 10:
        raise ValueError(f"{data}: only {len(rows)} frames with a rig label of the contact location "
                         "(labels.rec); record a calibration set (tfm-workstation calibrate)")
    # A calibration set is a handful of presses: split its images (by seed), not its episodes.
    perm = np.random.default_rng(cfg.seed).permutation(len(rows))
    n_val = max(1, round(len(rows) * cfg.val_fraction))
    val_idx, train_idx = perm[:n_val], perm[n_val:]
    x = clm_diffs(fc, rows, refs)
    y = torch.from_numpy(s)
    train_ds = torch.utils.data.TensorDataset(x[train_idx], y[train_idx])
    val_ds = torch.utils.data.TensorDataset(x[val_idx], y[val_idx])
    ccfg = CLMConfig.from_dict(model_config) if model_config else CLMConfig()
    model = CLM(ccfg).to(device)
    state_path = out / "clm.train_state.pt"
    opt, start_epoch, history = _optimizer_and_resume(model, cfg.lr, state_path, resume)

    def step(batch: Any) -> Tensor:
        diff, target = batch[0].to(device), batch[1].to(device)
        with _autocast(device, cfg.bf16):
            pred = model(diff)
        return torch.nn.functional.mse_loss(pred.float(), target)

    val_mae = math.nan
    for epoch in _bar(range(start_epoch + 1, cfg.epochs + 1), cfg.progress, desc="CLM epochs",
                      unit="epoch", initial=start_epoch, total=cfg.epochs):
        t0 = time.monotonic()
        g = torch.Generator()
        g.manual_seed(cfg.seed * 1000 + epoch)
        loader = torch.utils.data.DataLoader(train_ds, batch_size=cfg.batch_size, shuffle=True, generator=g)
        train_loss = _run_epoch(step, loader, True, model, opt, cfg.clip_norm, False, f"train {epoch}")
        t1 = time.monotonic()
        val_loader = torch.utils.data.DataLoader(val_ds, batch_size=256)
        val_loss = _run_epoch(step, val_loader, False, model, None, cfg.clip_norm, False, "val")
        with torch.no_grad():
            model.eval()
            val_mae = float(torch.cat([model(b[0].to(device)).float().cpu() - b[1] for b in val_loader])
                            .abs().mean())
        t2 = time.monotonic()
        history.wall_s += t2 - t0
        history.epochs.append({"epoch": epoch, "train_loss": train_loss, "val_loss": val_loss,
                               "val_mae_s": val_mae, "epoch_s": t1 - t0, "val_s": t2 - t1})
        if val_loss < history.best_val:
            history.best_val, history.best_epoch = val_loss, epoch
            save_model_folder(out, clm=_cpu_copy(model), half=cfg.fp16_weights)
        _save_state(state_path, model, opt, epoch, history)
    return _finish(out, cfg, history, data, {"train_images": len(train_idx), "val_images": n_val}, device)
