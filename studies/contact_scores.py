"""Study: how far above the image's noise does contact lift the contact score?

    .venv/bin/python studies/contact_scores.py --calibration data/mem-calib --pushes data/mem-mix

The controller's contact tracker (`workstation/control/contact.py`) declares contact when the
score (the mean of the largest ``top_fraction`` of |frame - reference| on the 64 x 64 model
image) crosses ``[contact] on_score``. This prints, from rig signals only (the dataset cache
without the sim's truth):

- for a calibration set (`tfm-workstation calibrate`): the score of the frames the robot's
  kinematics put out of contact (the noise floor, against the episode's own reference), and of
  the frames in contact, by press depth;
- for recorded pushes: each push's highest score against its first frame, and the score of
  its first frames after it (before any stem can touch), over all pushes and per planned
  contact zone; with ``--sizes``, the same at other
  image sizes than the models' 64 x 64 (the centre square resized, or ``full``: not resized),
  decoded from the recorded JPEGs, to see whether a finer image would lift the signal above
  the noise; with ``--score-frames``, each push through the controller's own contact tracker at
  ``[contact] score_frames`` = N (the score on the mean of the last N frames), on the image
  ``--image-size`` (``[contact] image_size``) with the map smoothed by ``--blur-px``.

docs/experiments.md, "The membrane plant, a first look", reports its output.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

DEPTH_BINS_MM = ((0.0, 0.25), (0.25, 0.5), (0.5, 1.0), (1.0, 1.6), (1.6, 2.1), (2.1, 3.1))


def _cache(folder: Path) -> Any:
    from workstation.data.dataset import FrameCache

    return FrameCache.build(folder)  # without the truth; reuses a cache that is already there


def _image(frames: Any, i: int) -> np.ndarray:
    return np.asarray(frames[i], dtype=np.float32) / 255.0


def calibration_scores(folder: Path, top_fraction: float) -> dict[str, Any]:
    from workstation.control.contact import displacement_score

    cache = _cache(folder)
    free, pressed = [], []
    for e in cache.episodes:
        ref = _image(cache.frames, e.reference)
        for i in range(e.start, e.start + e.count):
            score = displacement_score(_image(cache.frames, i), ref, top_fraction)
            if np.isfinite(cache.labels[i, 0]):
                pressed.append((score, float(cache.labels[i, 1]) * 1e3))
            else:
                free.append(score)
    out: dict[str, Any] = {"no_contact": {"frames": len(free)}, "by_depth_mm": []}
    if free:
        out["no_contact"].update(p50=float(np.percentile(free, 50)), max=float(np.max(free)))
    p = np.array(pressed).reshape(-1, 2)
    for lo, hi in DEPTH_BINS_MM:
        m = (p[:, 1] >= lo) & (p[:, 1] < hi)
        if m.any():
            q10, q50, q90 = np.percentile(p[m, 0], [10, 50, 90])
            out["by_depth_mm"].append({"depth_mm": [lo, hi], "frames": int(m.sum()),
                                       "p10": float(q10), "p50": float(q50), "p90": float(q90)})
    return out


def _push_summary(pushes: Any, top_fraction: float, first: int) -> dict[str, Any]:
    """Each push's highest score against its first frame and the scores of its first frames
    after it, summarised; ``pushes`` yields each push's images as (3, H, W) in [0, 1]."""
    from workstation.control.contact import displacement_score

    peaks, early = [], []
    for images in pushes:
        scores = [displacement_score(im, images[0], top_fraction) for im in images]
        peaks.append(max(scores))
        early += scores[1:first]
    q10, q50, q90 = np.percentile(peaks, [10, 50, 90])
    return {"pushes": len(peaks), "peak_p10": float(q10), "peak_p50": float(q50), "peak_p90": float(q90),
            "first_frames_p99": float(np.percentile(early, 99))}


def push_scores(folder: Path, top_fraction: float, episodes: int, first: int = 5) -> dict[str, Any]:
    """Every push's summary, and the same per planned contact zone (the episode's ``zone``, which
    the rig's plan sets: no truth)."""
    cache = _cache(folder)
    chosen = cache.episodes[:episodes]

    def images(eps: Any) -> Any:
        return ([_image(cache.frames, i) for i in range(e.start, e.start + e.count)] for e in eps)

    out = _push_summary(images(chosen), top_fraction, first)
    zones = sorted({e.meta.get("zone") for e in chosen if isinstance(e.meta.get("zone"), int)})
    out["by_zone"] = {str(z): _push_summary(images([e for e in chosen if e.meta.get("zone") == z]),
                                            top_fraction, first) for z in zones}
    return out


def _recorded_pushes(folder: Path, episodes: int) -> Any:
    """Each of the first ``episodes`` recorded pushes as (its zone, its camera frames as BGR
    images in capture order), decoded from the JPEGs."""
    from protocol.images import frame_image
    from protocol.messages import TactileFrame
    from workstation.data.dataset import _decoded
    from workstation.data.episode import list_episodes, read_episode

    for path in list_episodes(folder)[:episodes]:
        episode = read_episode(path)
        frames, _ = _decoded(episode.frames, TactileFrame)
        yield (episode.meta.get("zone", "?"),
               [frame_image(f) for f in sorted(frames, key=lambda f: f.capture_wall_ns)])


def _decoded_pushes(folder: Path, episodes: int, size: int) -> Any:
    """Each recorded push's frames as (zone, [(model image, score image)]), the score image the
    camera's centre square at ``size`` (to_model_image, as ControlStep.decode makes it)."""
    from workstation.models.preprocess import to_model_image

    for zone, bgrs in _recorded_pushes(folder, episodes):
        yield zone, [(to_model_image(b), to_model_image(b, size)) for b in bgrs]


def tracker_scores(folder: Path, top_fraction: float, score_frames: int, episodes: int,
                   noise_frames: int = 10, image_size: int = 64, blur_px: float = 0.0) -> dict[str, Any]:
    """Each push's frames through the controller's own ``ContactTracker`` (its reference: the mean
    of the first 5 frames; its score on the mean of the last ``score_frames``, at ``[contact]
    image_size`` and ``blur_px``): the noise floor (the first ``noise_frames`` scores once
    ``score_frames`` frames are in, before any stem can touch), and each push's highest score,
    over all pushes and per planned zone. At 64 x 64 the dataset cache's images; at any other
    size the recorded JPEGs decoded."""
    from workstation.control.config import ContactConfig
    from workstation.control.contact import ContactTracker

    cfg = ContactConfig(reference_frames=5, top_fraction=top_fraction, score_frames=score_frames,
                        image_size=image_size, blur_px=blur_px,
                        on_score=1e9, off_score=0.0)  # scores only: contact never declared
    if image_size == 64:
        cache = _cache(folder)
        pushes: Any = ((e.meta.get("zone", "?"),
                        [(_image(cache.frames, i), None) for i in range(e.start, e.start + e.count)])
                       for e in cache.episodes[:episodes])
    else:
        pushes = _decoded_pushes(folder, episodes, image_size)
    noise: list[float] = []
    peaks: dict[str, list[float]] = {}
    for zone, frames in pushes:
        tracker = ContactTracker(cfg)
        scores = [u.score for u in (tracker.update(im, sim) for im, sim in frames) if u.score is not None]
        noise += scores[score_frames - 1:score_frames - 1 + noise_frames]
        peaks.setdefault(str(zone), []).append(max(scores))
    floor = float(np.percentile(noise, 99))
    out: dict[str, Any] = {"score_frames": score_frames, "top_fraction": top_fraction,
                           "image_size": image_size, "blur_px": blur_px,
                           "pushes": sum(len(v) for v in peaks.values()), "noise_p99": floor,
                           "noise_max": float(np.max(noise)), "by_zone": {}}
    for zone, values in sorted(peaks.items()):
        q10, q50, q90 = np.percentile(values, [10, 50, 90])
        out["by_zone"][zone] = {"pushes": len(values), "peak_p10": float(q10), "peak_p50": float(q50),
                                "peak_p90": float(q90), "peak_p10_over_noise": float(q10) / floor,
                                "peak_p50_over_noise": float(q50) / floor}
    return out


def push_scores_at(folder: Path, size: int | None, top_fraction: float, episodes: int,
                   first: int = 5) -> dict[str, Any]:
    """As :func:`push_scores` on the recorded JPEGs' centre square, resized to ``size`` (None:
    the square as the camera gives it)."""
    import cv2

    def square(bgr: np.ndarray) -> np.ndarray:
        im = bgr.astype(np.float32) / 255.0
        h, w = im.shape[:2]
        side = min(h, w)
        im = im[(h - side) // 2:(h - side) // 2 + side, (w - side) // 2:(w - side) // 2 + side]
        if size is not None:
            im = cv2.resize(im, (size, size), interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(im.transpose(2, 0, 1))  # (3, H, W), as the model image

    pushes = ([square(b) for b in bgrs] for _, bgrs in _recorded_pushes(folder, episodes))
    out = _push_summary(pushes, top_fraction, first)
    noise = out["first_frames_p99"]
    return {"size": size or "full", **out,
            "peak_p50_over_noise": out["peak_p50"] / noise if noise > 0 else None}


def _sizes(text: str) -> list[int | None]:
    out: list[int | None] = []
    for item in text.split(","):
        item = item.strip()
        if item == "full":
            out.append(None)
        elif item.isdigit() and int(item) >= 8:
            out.append(int(item))
        else:
            raise argparse.ArgumentTypeError(f"expected sizes >= 8 or 'full', comma-separated, got {text!r}")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--calibration", type=Path, help="a calibration set (tfm-workstation calibrate)")
    p.add_argument("--pushes", type=Path, help="recorded pushes (tfm-workstation record)")
    p.add_argument("--episodes", type=int, default=40, help="pushes to read (default 40, the first)")
    p.add_argument("--top-fraction", type=float, default=0.05, help="as [contact] top_fraction")
    p.add_argument("--sizes", type=_sizes, default=None, metavar="N,N,full",
                   help="--pushes: also score the recorded JPEGs at these image sizes")
    p.add_argument("--score-frames", type=str, default=None, metavar="N,N",
                   help="--pushes: also run each push through the controller's contact tracker "
                        "with [contact] score_frames = N (the mean of the last N frames)")
    p.add_argument("--image-size", type=int, default=64, metavar="N",
                   help="--score-frames: the score's image, as [contact] image_size (default 64)")
    p.add_argument("--blur-px", type=float, default=0.0, metavar="SIGMA",
                   help="--score-frames: the score map's Gaussian sigma, as [contact] blur_px (default 0)")
    p.add_argument("--json", type=Path, help="also write the result here")
    args = p.parse_args(argv)
    if args.score_frames is not None:
        try:
            args.score_frames = [int(n) for n in args.score_frames.split(",")]
        except ValueError:
            p.error(f"--score-frames must be integers, got {args.score_frames!r}")
        if args.pushes is None or not args.score_frames or min(args.score_frames) < 1:
            p.error("--score-frames needs --pushes DIR and values >= 1")
    if args.calibration is None and args.pushes is None:
        p.error("give --calibration DIR, --pushes DIR or both")
    for name in ("calibration", "pushes"):
        folder = getattr(args, name)
        if folder is not None and not folder.is_dir():
            p.error(f"--{name}: {folder}: no such folder")
    if not 0.0 < args.top_fraction <= 1.0 or args.episodes < 1:
        p.error("--top-fraction must be in (0, 1] and --episodes >= 1")
    if args.sizes is not None and args.pushes is None:
        p.error("--sizes needs --pushes DIR")
    try:
        result = _scores(args)
    except ValueError as exc:  # EpisodeError and the dataset's own errors name the folder
        p.error(str(exc))
    text = json.dumps(result, indent=1)
    print(text)
    if args.json is not None:
        args.json.write_text(text + "\n")
    return 0


def _scores(args: argparse.Namespace) -> dict[str, Any]:
    result: dict[str, Any] = {"top_fraction": args.top_fraction}
    if args.calibration is not None:
        result["calibration"] = calibration_scores(args.calibration, args.top_fraction)
    if args.pushes is not None:
        result["pushes"] = push_scores(args.pushes, args.top_fraction, args.episodes)
        if args.score_frames is not None:
            result["tracker"] = [tracker_scores(args.pushes, args.top_fraction, n, args.episodes,
                                                image_size=args.image_size, blur_px=args.blur_px)
                                 for n in args.score_frames]
        if args.sizes is not None:
            result["pushes_by_size"] = [push_scores_at(args.pushes, size, args.top_fraction,
                                                       args.episodes) for size in args.sizes]
    return result


if __name__ == "__main__":
    sys.exit(main())
