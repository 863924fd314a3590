"""``tfm-workstation eval``: offline prediction metrics of a model folder on recorded episodes.

    tfm-workstation eval --model workstation/models/default --data data/sim-eval --json eval.json

Prints and writes (``--json``) MAE, MSE, PSNR and SSIM over the horizon, for the
last predicted frame (``*_last``) and per step, beside the copy-last-frame
baseline on the same windows, and the CLM's location error on the frames in
contact (fields: docs/protocol.md, "eval"). PSNR is the usual definition (255 peak on
[0, 255] images); the thesis's figures read 48.13 dB higher (see docs/learning.md).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any

from workstation.models import model_folder

log = logging.getLogger(__name__)


EXAMPLE = ("tfm-workstation eval --model workstation/models/default "
           "--data data/sim-eval --json runs/eval.json")


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser("eval", help="offline metrics of a model on a dataset", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=model_folder, default=None,
                   help="model folder or shipped name (default, small-tfm); default: the shipped default")
    p.add_argument("--data", type=Path, required=True, help="dataset folder of episodes")
    p.add_argument("--json", type=Path, help="write the result object here")
    p.add_argument("--stride", type=int, default=4,
                   help="frames between window starts (default 4, as train; 1 scores every window, "
                        "about 4x longer)")
    p.add_argument("--max-windows", type=int, default=0, help="evenly spaced subset (0: all)")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--bf16", action="store_true", help="bf16 autocast for the TFM (default fp32)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                   help="auto: a GPU when torch sees one, else the CPU (as train)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: all)")
    p.add_argument("--cache", type=Path, help="decoded-frame cache folder (default DATA/.cache-64)")
    p.add_argument("--against", type=model_folder, default=None, metavar="FULL_DIR",
                   help="instead: compare --model's TFM (a smaller option) with this folder's TFM on "
                        "the same windows, both read by FULL_DIR's CLM: mean |s difference| and "
                        "image MAE between the two rollouts")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from protocol.settings import ConfigError
    from workstation.data.episode import EpisodeError
    from workstation.learning.evaluate import evaluate
    from workstation.learning.train import pick_device
    from workstation.models.folder import DEFAULT_MODEL_DIR, ModelFolderError

    if args.stride < 1 or args.max_windows < 0 or args.batch_size < 1:
        raise ConfigError("eval: --stride and --batch-size must be >= 1, --max-windows >= 0")
    if args.threads:
        torch.set_num_threads(args.threads)
    model = args.model or DEFAULT_MODEL_DIR
    if args.against is not None:
        return _compare(args, model)
    try:
        device = pick_device(args.device).type
        result = evaluate(model, args.data, stride=args.stride, batch_size=args.batch_size, bf16=args.bf16,
                          device=device, max_windows=args.max_windows, cache=args.cache,
                          progress=not args.no_progress)
    except (EpisodeError, ModelFolderError, ValueError) as exc:
        raise ConfigError(f"eval: {exc}") from None
    text = json.dumps(result, indent=1)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    b, cm = result["baseline_copy_last"], result["baseline_context_mean"]
    print(f"{'':10s} {'model':>10s} {'copy-last':>10s} {'ctx-mean':>10s}")
    for m in ("mae", "mse", "psnr", "ssim", "mae_last", "ssim_last"):
        print(f"{m:10s} {result[m]:10.5f} {b[m]:10.5f} {cm[m]:10.5f}")
    print(f"clm_location_mae {result['clm_location_mae']}")
    if "interrupted" in result:
        print(f"interrupted: {result['interrupted']} (the figures above cover those only)")
        return 130
    return 0


def _compare(args: argparse.Namespace, model: Path) -> int:
    from protocol.settings import ConfigError
    from workstation.data.episode import EpisodeError
    from workstation.learning.evaluate import compare_tfms
    from workstation.learning.train import pick_device
    from workstation.models.folder import ModelFolderError

    try:
        result = compare_tfms(model, args.against, args.data, stride=args.stride, batch_size=args.batch_size,
                              device=pick_device(args.device).type, max_windows=args.max_windows,
                              cache=args.cache, progress=not args.no_progress)
    except (EpisodeError, ModelFolderError, ValueError) as exc:
        raise ConfigError(f"eval --against: {exc}") from None
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    print(f"{result['windows']} windows: mean |s option - s full| {result['s_abs_diff']:.4f} "
          f"(max {result['s_abs_diff_max']:.4f}; copy-last's {result['copy_last_s_abs_diff']:.4f}), "
          f"image MAE between them {result['image_mae']:.5f}")
    m = result["mae_vs_recorded"]
    print(f"MAE against the recorded frames: option {m['option']:.5f}, full {m['full']:.5f}, "
          f"copy-last {m['copy_last']:.5f}")
    return 0
