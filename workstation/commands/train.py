"""``tfm-workstation train tfm|clm|drift``: train a model from recorded episodes into a model folder.

    # the TFM on sim pushes (thesis recipe: L1, Adam 1e-4, clipping, best by validation)
    tfm-workstation train tfm --data data/sim-train --out runs/m1 --epochs 10 --stride 4 --bf16
    # the CLM on the calibration set (tfm-workstation calibrate: labels from the robot), same folder
    tfm-workstation train clm --data data/rig-calib --out runs/m1 --epochs 30
    # carry on where a stopped run left off (weights, optimiser, history)
    tfm-workstation train tfm --data data/sim-train --out runs/m1 --epochs 20 --resume
    # the drift head d-FPC reads its predicted stem motion from, into a folder with a TFM and CLM:
    # the pushes labelled by that CLM's readings, plus the calibration set's slides
    tfm-workstation train drift --data data/sim-mix --val data/sim-eval-closed --out runs/m1 \
        --calibration data/rig-calib --steps 3000
    # the turn model the PFC plans with (workstation/control/pfc.py), from pushes that held random
    # turns (studies/turn_model.py record), into a folder with a TFM and CLM
    tfm-workstation train turn --samples runs/turns-11.json,runs/turns-12.json --out runs/m1

Uses a GPU when torch sees one (``--device auto``), else the CPU; ``--bf16``
turns on bf16 autocast (about 3x faster on a CPU with AMX). No training reads the
simulator's ground truth (the dataset cache they load hides it) except ``train drift
--labels sim-truth``, an ablation that says so in the manifest. Writes ``tfm.pt`` /
``clm.pt`` (best epoch), ``scalers.json``, ``training.json``, the loss-curve PNG
and a ``*.train_state.pt`` after every epoch.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any

from workstation.models.tfm import OUTPUTS

log = logging.getLogger(__name__)


EXAMPLE = "tfm-workstation train clm --data data/sim-calib --out runs/m1 --epochs 30"


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser("train", help="train the TFM, the CLM, the drift head or the turn model",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", choices=("tfm", "clm", "drift", "turn"))
    p.add_argument("--samples", default=None, metavar="FILE,FILE",
                   help="turn: comma-separated hand-over samples (studies/turn_model.py record)")
    p.add_argument("--ridge", type=float, default=1e-6,
                   help="turn: ridge of the least squares (default 1e-6)")
    p.add_argument("--val", type=Path, help="drift: the episodes it is scored on (not --data)")
    p.add_argument("--steps", type=int, default=3000,
                   help="drift: Adam steps (default 3000); it samples windows at random, so it counts "
                        "steps, not --epochs")
    p.add_argument("--labels", choices=("clm", "sim-truth"), default="clm",
                   help="drift: the stem locations its targets are made of: clm (default), the CLM of "
                        "--out reading the pushes, what a rig has; sim-truth, the simulator's truth "
                        "(an ablation only, recorded in the manifest)")
    p.add_argument("--clm", type=Path, metavar="DIR",
                   help="drift, --labels clm: take the CLM that labels the pushes from this model folder "
                        "(default: the one in --out)")
    p.add_argument("--label-top-fraction", type=float, default=None,
                   help="drift, --labels clm: the push frames the CLM labels are those whose contact score "
                        "on the model image (this largest fraction of pixels, default 0.05) reaches "
                        "--label-on-score (default 0.03, the [contact] defaults the shipped head was trained "
                        "with; on the membrane plant 0.02 and 0.008 keep most pushes near the tip)")
    p.add_argument("--label-on-score", type=float, default=None, help="drift: see --label-top-fraction")
    p.add_argument("--calibration", type=Path, metavar="DIR",
                   help="drift: add this calibration set (tfm-workstation calibrate) by its rig labels: "
                        "its slides at known speeds and its held presses")
    p.add_argument("--data", type=Path, help="dataset folder of episodes (tfm, clm, drift)")
    p.add_argument("--out", type=Path, required=True, help="model folder to write (created if needed)")
    p.add_argument("--epochs", type=int, default=10, help="total epochs (default 10)")
    p.add_argument("--batch-size", type=int, default=None, help="default 8 (drift: 64)")
    p.add_argument("--lr", type=float, default=None,
                   help="Adam learning rate (default 1e-4, thesis; drift: 1e-3)")
    p.add_argument("--clip-norm", type=float, default=1.0, help="gradient-norm clip (default 1)")
    p.add_argument("--seed", type=int, default=0, help="split / init / shuffle seed (default 0)")
    p.add_argument("--val-fraction", type=float, default=None,
                   help="held-out share (default 0.1; turn: of the scenes, default 0.2)")
    p.add_argument("--stride", type=int, default=4, help="TFM: frames between window starts (default 4)")
    p.add_argument("--contact-only", action="store_true", help="TFM: windows with contact only")
    p.add_argument("--max-train-windows", type=int, default=0, help="TFM: cap per epoch (0: all)")
    p.add_argument("--max-val-windows", type=int, default=0, help="TFM: validation subset (0: all)")
    p.add_argument("--no-identity-init", action="store_true",
                   help="TFM: plain random init of the skip conv (default: pass-through of the frame)")
    p.add_argument("--output", choices=OUTPUTS, default="thesis",
                   help="TFM output stage: the thesis's tanh skip (default; step 1 of the recipe), "
                        "warp (the change to the current frame + a local warp) or denoise (the warp "
                        "of the context mean, on the 8-bit grid); see docs/models.md")
    p.add_argument("--enc-channels", type=_channels, default=None, metavar="A,B",
                   help="TFM: the two encoder convs' outputs (default 64,128, the thesis's); the second "
                        "is the first ConvLSTM's width. A smaller TFM for a CPU-only lab: docs/models.md. "
                        "Give the same on --resume")
    p.add_argument("--dec-channels", type=int, default=None, metavar="N",
                   help="TFM: the first decoder conv's output (default 64)")
    p.add_argument("--init-from", type=Path, metavar="DIR",
                   help="TFM: start from the weights of this model folder (fine-tuning)")
    p.add_argument("--warmup-epochs", type=int, default=0,
                   help="TFM: first epochs roll out only --warmup-horizon frames (cheap steps)")
    p.add_argument("--warmup-horizon", type=int, default=1, help="TFM: warm-up rollout length (default 1)")
    p.add_argument("--teacher-forcing", action="store_true", help="TFM: true frames after the context")
    p.add_argument("--bf16", action="store_true", help="bf16 autocast")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: all)")
    p.add_argument("--fp32-weights", action="store_true", help="store fp32 weights (default fp16)")
    p.add_argument("--resume", action="store_true", help="continue from OUT's training state")
    p.add_argument("--cache", type=Path, help="decoded-frame cache folder (default DATA/.cache-64)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run, interrupted="tfm and clm: every finished epoch is in --out (the best weights "
                                          "and the training state: --resume carries on); drift: nothing, it "
                                          "writes at the end")


def _channels(text: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two channel counts A,B, got {text!r}") from None
    if a < 1 or b < 1:
        raise argparse.ArgumentTypeError(f"channel counts must be >= 1, got {text!r}")
    return a, b


def run(args: argparse.Namespace) -> int:
    from protocol.settings import ConfigError
    from workstation.data.episode import EpisodeError
    from workstation.learning.train import TrainConfig, train

    if args.model == "turn":
        return _run_turn(args)
    if args.samples is not None:
        raise ConfigError(f"train {args.model}: --samples is for train turn")
    if args.data is None:
        raise ConfigError(f"train {args.model}: --data FOLDER is required")
    if args.model == "drift":
        return _run_drift(args)
    try:
        cfg = TrainConfig(model=args.model, epochs=args.epochs,
                          batch_size=8 if args.batch_size is None else args.batch_size,
                          lr=1e-4 if args.lr is None else args.lr,
                          clip_norm=args.clip_norm, seed=args.seed,
                          val_fraction=0.1 if args.val_fraction is None else args.val_fraction,
                          stride=args.stride, contact_only=args.contact_only,
                          max_train_windows=args.max_train_windows, max_val_windows=args.max_val_windows,
                          identity_skip_init=not args.no_identity_init, output=args.output,
                          init_from=str(args.init_from or ""),
                          warmup_epochs=args.warmup_epochs,
                          warmup_horizon=args.warmup_horizon, bf16=args.bf16, device=args.device,
                          threads=args.threads, teacher_forcing=args.teacher_forcing,
                          fp16_weights=not args.fp32_weights, progress=not args.no_progress)
    except ValueError as exc:
        raise ConfigError(f"train: {exc}") from None
    try:
        arch: dict[str, Any] = {}
        if args.enc_channels is not None:
            arch["enc_channels"] = args.enc_channels
        if args.dec_channels is not None:
            if args.dec_channels < 1:
                raise ValueError(f"--dec-channels must be >= 1, got {args.dec_channels}")
            arch["dec_channels"] = args.dec_channels
        if arch and args.model != "tfm":
            raise ValueError("--enc-channels and --dec-channels are TFM options")
        record = train(args.data, args.out, cfg, resume=args.resume, cache=args.cache, model_config=arch)
    except (EpisodeError, ValueError) as exc:
        raise ConfigError(f"train: {exc}") from None
    final = record.get("final", {})
    print(json.dumps({"model": args.model, "out": str(args.out), "epochs": record["epochs"],
                      "best_epoch": record["best_epoch"], "best_val_loss": record["best_val_loss"],
                      "seconds_per_epoch": record["seconds_per_epoch"], "final": final}))
    return 0


def _run_drift(args: argparse.Namespace) -> int:
    from protocol.settings import ConfigError
    from workstation.data.episode import EpisodeError
    from workstation.learning.drift import DriftTrainConfig, LabelMask, train_drift
    from workstation.models.folder import ModelFolderError

    if args.val is None:
        raise ConfigError("train drift: --val FOLDER is required (episodes to score the head on)")
    if args.labels != "clm" and (args.label_top_fraction is not None or args.label_on_score is not None):
        raise ConfigError("train drift: --label-top-fraction and --label-on-score pick the frames the CLM "
                          "labels; they need --labels clm")
    try:
        mask = LabelMask(args.label_top_fraction, args.label_on_score)
    except ValueError as exc:
        raise ConfigError(f"train drift: {exc}") from None
    batch = 64 if args.batch_size is None else args.batch_size
    lr = 1e-3 if args.lr is None else args.lr
    try:
        cfg = DriftTrainConfig(steps=args.steps, batch_size=batch, lr=lr,
                               seed=args.seed, threads=args.threads, fp16_weights=not args.fp32_weights)
        record = train_drift(args.data, args.val, args.out, cfg,
                             log=(lambda m: None) if args.no_progress else print, labels=args.labels,
                             calibration=args.calibration, clm_from=args.clm,
                             mask=mask)
    except (EpisodeError, ModelFolderError, ValueError) as exc:
        raise ConfigError(f"train drift: {exc}") from None
    print(json.dumps({"model": "drift", "out": str(args.out), **record}))
    return 0


def _run_turn(args: argparse.Namespace) -> int:
    """Fit the turn model on ``--samples`` and sign it into the model folder ``--out``."""
    from protocol.settings import ConfigError
    from workstation.learning.turn import SamplesError, fit_turn, load_samples
    from workstation.models.folder import ModelFolderError, load_model_folder, save_model_folder

    if args.data is not None:
        raise ConfigError("train turn: it fits on --samples FILE,FILE, not --data")
    paths = [Path(s) for s in (args.samples or "").split(",") if s]
    if not paths:
        raise ConfigError("train turn: --samples FILE,FILE is required (studies/turn_model.py record)")
    val_fraction = 0.2 if args.val_fraction is None else args.val_fraction
    try:
        bundle = load_model_folder(args.out)  # the TFM and CLM whose readings labelled the samples
        samples = load_samples(paths)
        model, report = fit_turn(samples, ridge=args.ridge, val_fraction=val_fraction, seed=args.seed)
        meta = dict(bundle.meta or {})
        meta["turn"] = {k: v for k, v in report.items() if k not in ("r2_left_out", "gain_at_mean_state")}
        meta["turn"]["command"] = (f"tfm-workstation train turn --samples {args.samples} --ridge "
                                   f"{args.ridge:g} --val-fraction {val_fraction:g} --seed {args.seed}")
        meta["turn"]["recorded_with"] = "studies/turn_model.py record --seed SEED --repeats REPEATS"
        save_model_folder(args.out, meta=meta, turn_json=model.to_json())
    except (ModelFolderError, SamplesError, ValueError) as exc:
        raise ConfigError(f"train turn: {exc}") from None
    r2 = report["r2_left_out"]
    print(json.dumps({"model": "turn", "out": str(args.out), "samples": report["samples"],
                      "scenes": report["scenes"], "horizon": report["horizon"],
                      "residual": report["residual"],
                      "r2_left_out_at": {str(k): r2[k - 1] for k in (10, 18, 27, 36) if k <= len(r2)}}))
    return 0
