"""Study: how late does the contact tracker see the stem, per score variant?

    .venv/bin/python studies/contact_delay.py --seed 101 --repeats 5 --variants 64:0:0.02,128:2:0.005

Open-loop pushes in the lockstep sim (single stem, linear push, zones 1-3, ``--repeats`` scenes
a zone, the shipped model folder's renderer). Every frame the controller would see is kept at
each image size asked for; then, per variant SIZE:BLUR:TOP (``[contact] image_size``,
``blur_px``, ``top_fraction``; ``score_frames`` 3, the reference the mean of the first 5 push
frames, as the controller), the score of every push frame. The noise floor is the highest
score before the stem touches, over all pushes (the frames up to 0.1 s before the sim's true
first contact). Printed per variant and threshold (``--thresholds``: multiples of that floor):
the median delay from the true contact to the first frame at or over the threshold, and the
pushes where it never comes, per zone.

This is a diagnostic on the sim's truth (when the stem really touched), so it runs on tuning
seeds only: it refuses the evaluation seeds of workstation/experiment/seeds.toml. The
thresholds it prints are not rig signals; the shipped threshold is checked against the
recorded pushes' own noise floor with studies/contact_scores.py. docs/experiments.md, "The
membrane plant, a fifth look", reports its output.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

NOISE_MARGIN_FRAMES = 6  # the floor's frames end this many frames (0.1 s) before the true contact


def _variants(text: str) -> list[tuple[int, float, float]]:
    out = []
    for item in text.split(","):
        try:
            size, blur, top = item.split(":")
            v = (int(size), float(blur), float(top))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected SIZE:BLUR:TOP, comma-separated, "
                                             f"got {item!r}") from None
        if not (16 <= v[0] <= 1024 and 0.0 <= v[1] <= v[0] / 4 and 0.0 < v[2] <= 1.0):
            raise argparse.ArgumentTypeError(f"{item!r}: need 16 <= SIZE <= 1024, 0 <= BLUR <= SIZE/4, "
                                             "0 < TOP <= 1")
        out.append(v)
    return out


def _floats(text: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers, comma-separated, got {text!r}") from None
    if not values or min(values) <= 0:
        raise argparse.ArgumentTypeError(f"thresholds must be > 0, got {text!r}")
    return values


def _pushes(seed: int, repeats: int, sizes: list[int]) -> list[tuple[int, int, dict[int, np.ndarray]]]:
    """Per open-loop push: its zone, the push frame of the true first contact, and every push
    frame at each size ((frames, 3, N, N))."""
    import workstation.control.stack as stack_module
    from workstation.control.stack import load_models, load_stack
    from workstation.experiment.config import ExperimentConfig
    from workstation.experiment.results import plan_trials
    from workstation.experiment.runner import run_trial
    from workstation.models import DEFAULT_MODEL_DIR
    from workstation.models.preprocess import MODEL_IMAGE_SIZE, to_model_image

    kept: list[dict[int, np.ndarray]] = []
    original = stack_module.to_model_image

    def keep(bgr: np.ndarray, size: int = MODEL_IMAGE_SIZE) -> np.ndarray:
        if size == MODEL_IMAGE_SIZE:  # once a frame (decode also makes the contact image)
            kept.append({n: to_model_image(bgr, n) for n in sizes})
        return original(bgr, size)

    stack = load_stack(load_models(DEFAULT_MODEL_DIR), model_dir=DEFAULT_MODEL_DIR)
    cfg = ExperimentConfig()
    out = []
    stack_module.to_model_image = keep  # ControlStep.decode's own call: every frame it sees
    try:
        for spec in plan_trials(seed, ["open-loop"], ["linear"], ["single"], [1, 2, 3], repeats):
            kept.clear()
            r = run_trial(spec, cfg, stack, latency_ms=0.0)
            frames = kept[-len(r.t_s):]  # the push's frames (those before are the settle)
            touch = next((i for i, s in enumerate(r.s_true) if s is not None), None)
            if touch is None:
                continue
            out.append((spec.zone, touch, {n: np.stack([f[n] for f in frames]) for n in sizes}))
    finally:
        stack_module.to_model_image = original
    return out


def delays(pushes: list[tuple[int, int, dict[int, np.ndarray]]], variant: tuple[int, float, float],
           thresholds: list[float], score_frames: int = 3, reference_frames: int = 5) -> dict[str, Any]:
    from workstation.control.config import ContactConfig
    from workstation.control.contact import ContactTracker

    size, blur, top = variant
    cfg = ContactConfig(reference_frames=reference_frames, top_fraction=top, score_frames=score_frames,
                        image_size=size, blur_px=blur, on_score=1e9, off_score=0.0)  # scores only
    traces = []
    for zone, touch, frames in pushes:
        tracker = ContactTracker(cfg)  # the controller's own: reference, mean of the last frames
        updates = (tracker.update(im, im) for im in frames[size])
        scores = np.array([u.score for u in updates if u.score is not None])
        traces.append((zone, touch - reference_frames, scores))
    floor = max(float(s[:max(1, k - NOISE_MARGIN_FRAMES)].max()) for _, k, s in traces)
    out: dict[str, Any] = {"image_size": size, "blur_px": blur, "top_fraction": top, "noise_floor": floor,
                           "by_threshold": []}
    for m in thresholds:
        per_zone: dict[str, Any] = {}
        for zone in sorted({z for z, _, _ in traces}):
            d = []
            for z, k, s in traces:
                if z == zone:
                    hit = np.nonzero(s[max(0, k):] >= m * floor)[0]
                    d.append(hit[0] / 60.0 if len(hit) else float("inf"))
            median = float(np.median(d))  # inf when half of them never reach it
            per_zone[str(zone)] = {"pushes": len(d), "never": int(np.sum(~np.isfinite(d))),
                                   "median_delay_s": median if np.isfinite(median) else None}
        out["by_threshold"].append({"times_floor": m, "score": m * floor, "zones": per_zone})
    return out


def _delay(value: float | None) -> str:
    return "never" if value is None else f"{value:.2f} s"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seed", type=int, default=101, help="a tuning seed (default 101)")
    p.add_argument("--repeats", type=int, default=5, help="scenes a zone (default 5)")
    p.add_argument("--variants", type=_variants, default=_variants("64:0:0.02,128:2:0.005"),
                   metavar="SIZE:BLUR:TOP,...", help="score variants (default 64:0:0.02,128:2:0.005)")
    p.add_argument("--thresholds", type=_floats, default=[1.3, 1.8], metavar="M,M",
                   help="thresholds as multiples of the noise floor (default 1.3,1.8)")
    p.add_argument("--json", type=Path, help="also write the result here")
    args = p.parse_args(argv)
    if not 1 <= args.repeats <= 50:
        p.error(f"--repeats must be in 1..50, got {args.repeats}")
    from protocol.settings import ConfigError
    from workstation.experiment.seeds import refuse_tuning

    try:
        refuse_tuning(args.seed)
    except ConfigError as exc:
        p.error(str(exc))
    pushes = _pushes(args.seed, args.repeats, sorted({v[0] for v in args.variants}))
    result = {"seed": args.seed, "repeats": args.repeats,
              "variants": [delays(pushes, v, args.thresholds) for v in args.variants]}
    for v in result["variants"]:
        for t in v["by_threshold"]:
            cells = "  ".join(f"z{z} {_delay(c['median_delay_s'])} (never {c['never']}/{c['pushes']})"
                              for z, c in t["zones"].items())
            print(f"{v['image_size']:4d} px blur {v['blur_px']:.1f} top {v['top_fraction']:.3f}: floor "
                  f"{v['noise_floor']:.4f}, at {t['times_floor']:.1f}x ({t['score']:.4f}): {cells}")
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
