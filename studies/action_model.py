"""A linear action-conditioned forecast of the stem, identified from what a rig records.

    .venv/bin/python studies/action_model.py --data data/mem3-open,data/mem3-servo \\
        --val data/mem3-val --out runs/action-model.json

``studies/pfc_trials.py`` asks what a *perfect* action-conditioned forecast would let a
predictive functional controller do. This fits the simplest forecast a rig could have: a
linear one. On every recorded push, per frame t (rig signals only: the folder's CLM reading
each frame the image puts in contact (``LABEL_MASK``), smoothed over 3 readings; the
wrist's yaw from the robot poses; the push direction), it fits by least squares, jointly over
every horizon step k = 1..H,

    s_{t+k} - s_t = alpha_k v_t + c_k + sum_{m=1..M} h_m g (u_{t+k-m} - u_{t-m})

with v_t the CLM's velocity (s_t - s_{t-2}) / 2T, u_t the wrist's yaw rate over the frame
interval after t (the residual: the reference pushes hold the yaw), g the controllers' sign
(``stem_shift_sign``), and h the impulse response of the stem's location to g u, shared by
every k: a linear time-invariant response to the wrist's turn over M frames on top of a free
drift carried by the present velocity. Held at u from now, the turn changes the forecast by
u g sum_{m<=k} h_m, the step response it prints. It reports the fit on ``--val`` (R^2 per k,
on the same CLM labels) and, with ``--truth-check``, the same R^2 against the sim's true s
(evaluation only: nothing is fitted on it). ``--out`` writes the coefficients, which
``studies/pfc_trials.py --linear FILE`` runs in the loop.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

FRAME_PERIOD_S = 1.0 / 60.0


#: The push frames the CLM labels: the fourth look's contact setting on the models' image
#: (docs/experiments.md). The `train drift` default (the largest 5 %, on at 0.03) misses most
#: pushes near the tip on the membrane plant (docs/learning.md).
LABEL_MASK = (0.02, 0.008)


def episode_series(fc: Any, s: np.ndarray) -> list[dict[str, np.ndarray]]:
    """Per episode: smoothed CLM location (NaN out of contact), signed yaw rate g u, and g."""
    from workstation.control.controllers import stem_shift_sign
    from workstation.geometry import euler_zyx_to_quat

    out = []
    for e in fc.episodes:
        if e.meta.get("kind") != "push" or e.count < 20:
            continue
        rows = slice(e.start, e.start + e.count)
        poses = np.asarray(fc.poses[rows], np.float64)
        yaw = np.unwrap(poses[:, 3])
        u = np.zeros(e.count)
        u[:-1] = np.diff(yaw) / FRAME_PERIOD_S
        direction = int((e.meta.get("push") or {}).get("direction", e.meta.get("direction", 1)))
        q = euler_zyx_to_quat(float(poses[0, 3]), float(poses[0, 4]), float(poses[0, 5]))
        g = stem_shift_sign(q, direction)
        raw = np.asarray(s[rows], np.float64)
        smooth = np.full(e.count, np.nan)
        for t in range(2, e.count):
            w = raw[t - 2:t + 1]
            if np.all(np.isfinite(w)):
                smooth[t] = float(np.mean(w))
        out.append({"s": smooth, "gu": g * u, "g": np.array([g])})
    return out


def design(series: list[dict[str, np.ndarray]], horizon: int, memory: int, stride: int = 1
           ) -> tuple[np.ndarray, np.ndarray]:
    """(X, y) over every (t, k) with s_t, s_{t-2} and s_{t+k} known; columns: alpha_1..H,
    c_1..H, h_1..M."""
    xs, ys = [], []
    for ep in series:
        s, gu = ep["s"], ep["gu"]
        n = len(s)
        pad = np.concatenate([np.zeros(memory), gu, np.zeros(horizon)])  # pad[i + memory] = gu[i]
        for t in range(2 + memory // 4, n - 1, stride):
            if not (np.isfinite(s[t]) and np.isfinite(s[t - 2])):
                continue
            v = (s[t] - s[t - 2]) / (2 * FRAME_PERIOD_S)
            for k in range(1, horizon + 1):
                if t + k >= n or not np.isfinite(s[t + k]):
                    break
                row = np.zeros(2 * horizon + memory)
                row[k - 1] = v
                row[horizon + k - 1] = 1.0
                m = np.arange(1, memory + 1)
                row[2 * horizon:] = pad[t + k - m + memory] - pad[t - m + memory]
                xs.append(row)
                ys.append(s[t + k] - s[t])
    if not xs:
        raise ValueError("no (t, k) pair in contact: are these recorded pushes?")
    return np.asarray(xs), np.asarray(ys)


def quadratic_shape(delay: int, memory: int) -> np.ndarray:
    """The impulse response whose step response is max(0, k - delay)^2 (k in frames): a turn
    held from now changes the stem's sliding rate in proportion to the angle it has made, after
    ``delay`` frames (the shape studies/action_effect.py measures on the oracle)."""
    k = np.arange(0, memory + 1, dtype=float)
    step = np.maximum(0.0, k - delay) ** 2
    return np.diff(step)


def fit_quadratic(x: np.ndarray, y: np.ndarray, horizon: int, memory: int, delays: list[int]
                  ) -> tuple[int, float, list[float]]:
    """(delay, b, SSE per delay): the free part and b h(delay) fitted jointly, per delay."""
    sse, coefs = [], []
    for d in delays:
        col = x[:, 2 * horizon:] @ quadratic_shape(d, memory)
        xd = np.column_stack([x[:, :2 * horizon], col])
        theta, *_ = np.linalg.lstsq(xd, y, rcond=None)
        sse.append(float(np.sum((y - xd @ theta) ** 2)))
        coefs.append(float(theta[-1]))
    i = int(np.argmin(sse))
    return delays[i], coefs[i], sse


def r2_per_k(series: list[dict[str, np.ndarray]], coef: dict[str, Any]) -> list[float]:
    horizon, memory = len(coef["alpha"]), len(coef["h"])
    x, y = design(series, horizon, memory)
    theta = np.concatenate([coef["alpha"], coef["c"], coef["h"]])
    pred = x @ theta
    k = np.argmax(x[:, horizon:2 * horizon], axis=1)
    out = []
    for j in range(horizon):
        sel = k == j
        resid = y[sel] - pred[sel]
        out.append(float(1 - np.sum(resid ** 2) / max(np.sum((y[sel] - y[sel].mean()) ** 2), 1e-12)))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="comma-separated folders of recorded pushes (fitted on)")
    p.add_argument("--val", type=Path, required=True, help="recorded pushes the fit is scored on")
    p.add_argument("--model", type=Path, default=None, help="model folder whose CLM reads the pushes "
                                                           "(default: the shipped default)")
    p.add_argument("--horizon", type=int, default=36)
    p.add_argument("--memory", type=int, default=48, help="M, frames of the impulse response")
    p.add_argument("--ridge", type=float, default=1e-6)
    p.add_argument("--kernel", choices=("quadratic", "fir"), default="quadratic",
                   help="the turn's impulse response: quadratic (one gain b and a delay, fitted on "
                        "--kernel-data, where the turns are exogenous; default) or fir (M free taps, "
                        "fitted on every --data folder: biased where a servo chose the turns)")
    p.add_argument("--kernel-data", default=None,
                   help="comma-separated folders the quadratic kernel is fitted on (default: the first "
                        "--data folder; give open-loop recordings: a servo's turns follow the stem)")
    p.add_argument("--delays", default="0,4,8,12,16", help="quadratic kernel: delays tried, frames")
    p.add_argument("--stride", type=int, default=2, help="every N-th frame t of the fitting set")
    p.add_argument("--truth-check", action="store_true",
                   help="also score the fit against the sim's true s on --val (evaluation only)")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    folders = [Path(f) for f in args.data.split(",") if f]
    for f in [*folders, args.val]:
        if not f.is_dir():
            p.error(f"{f}: no such folder")
    if args.val in folders:
        p.error("--val must not be one of the --data folders")
    kernel_folders = [Path(f) for f in (args.kernel_data or str(folders[0])).split(",") if f]
    for f in kernel_folders:
        if not f.is_dir():
            p.error(f"--kernel-data: {f}: no such folder")
    try:
        delays = [int(d) for d in args.delays.split(",")]
    except ValueError:
        p.error(f"--delays: expected comma-separated integers, got {args.delays!r}")
    if not delays or min(delays) < 0 or max(delays) >= args.memory:
        p.error("--delays must lie in 0..memory - 1")
    if not (1 <= args.horizon <= 90 and 1 <= args.memory <= 120 and args.stride >= 1 and args.ridge >= 0):
        p.error("--horizon 1..90, --memory 1..120, --stride >= 1, --ridge >= 0")

    import torch

    from workstation.data.dataset import FrameCache
    from workstation.learning.drift import LabelMask, clm_readings
    from workstation.models.folder import DEFAULT_MODEL_DIR, load_clm

    torch.set_num_threads(1)
    clm = load_clm(args.model or DEFAULT_MODEL_DIR)
    mask = LabelMask(*LABEL_MASK)
    read: dict[Path, list[dict[str, np.ndarray]]] = {}

    def series_of(folder: Path) -> list[dict[str, np.ndarray]]:
        """The folder's pushes as CLM series, read once however many roles it plays."""
        if folder not in read:
            fc = FrameCache.build(folder, None, progress=False)
            read[folder] = episode_series(fc, clm_readings(fc, clm, mask))
        return read[folder]

    fit_series = [ep for f in folders for ep in series_of(f)]
    x, y = design(fit_series, args.horizon, args.memory, args.stride)
    h = args.horizon
    kernel_info: dict[str, Any] = {"kernel": args.kernel}
    if args.kernel == "fir":
        xtx = x.T @ x + args.ridge * len(y) * np.eye(x.shape[1])
        theta = np.linalg.solve(xtx, x.T @ y)
        taps = theta[2 * h:]
    else:
        kernel_series = [ep for f in kernel_folders for ep in series_of(f)]
        xk, yk = design(kernel_series, h, args.memory, args.stride)
        delay, b, sse = fit_quadratic(xk, yk, h, args.memory, delays)
        taps = b * quadratic_shape(delay, args.memory)
        # the free part on every folder, the turn's fitted effect taken out first
        resid = y - x[:, 2 * h:] @ taps
        free = x[:, :2 * h]
        theta = np.concatenate([np.linalg.solve(free.T @ free + args.ridge * len(y) * np.eye(2 * h),
                                                free.T @ resid), taps])
        kernel_info.update({"kernel_data": [str(f) for f in kernel_folders], "delay_frames": delay,
                            "b": b, "sse_per_delay": dict(zip(map(str, delays), sse, strict=True))})
        print(f"quadratic kernel on {len(kernel_series)} pushes: delay {delay} frames, b {b:+.3e} "
              f"(SSE per delay {', '.join(f'{d}: {v:.4f}' for d, v in zip(delays, sse, strict=True))})")
    coef = {"alpha": theta[:h].tolist(), "c": theta[h:2 * h].tolist(), "h": taps.tolist()}
    step = np.cumsum(taps)
    vfc = FrameCache.build(args.val, None, progress=False, truth=args.truth_check)
    val_series = episode_series(vfc, clm_readings(vfc, clm, mask))
    r2 = r2_per_k(val_series, coef)
    print(f"fitted on {len(fit_series)} pushes ({len(y)} (t, k) pairs), scored on {len(val_series)}")
    print("| k | ms | alpha_k | c_k | step response to g u = 1 rad/s | R^2 on val (CLM) |")
    print("|---|---|---|---|---|---|")
    for k in (1, 5, 10, 18, 27, 36):
        if k <= h:
            print(f"| {k} | {k * 1e3 / 60:.0f} | {coef['alpha'][k - 1]:+.4f} | {coef['c'][k - 1]:+.5f} | "
                  f"{step[min(k, args.memory) - 1]:+.5f} | {r2[k - 1]:.3f} |")
    result: dict[str, Any] = {"horizon": h, "memory": args.memory, "frame_period_s": FRAME_PERIOD_S,
                              "data": [str(f) for f in folders], "val": str(args.val),
                              "model": str(args.model or DEFAULT_MODEL_DIR), "r2_val_clm": r2,
                              **kernel_info, **coef}
    if args.truth_check:
        r2t = r2_per_k(episode_series(vfc, np.asarray(vfc.s_true, np.float64)), coef)
        result["r2_val_truth"] = r2t
        print("R^2 against the sim's truth on val (evaluation only), k = 1 / 10 / 36: "
              f"{r2t[0]:.3f} / {r2t[min(9, h - 1)]:.3f} / {r2t[-1]:.3f}")
    if args.out:
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
