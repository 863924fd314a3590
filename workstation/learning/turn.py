"""Fitting the PFC's turn model (workstation/control/pfc.py) on pushes that held random turns.

    tfm-workstation train turn --samples runs/turns-11.json,runs/turns-12.json \\
        --out workstation/models/default

A sample is one hand-over of a push (``studies/turn_model.py record``, the lockstep sim; a rig
runs the same routine through its bridge): what the controller had at that step (the CLM's
s_t, s_ref and velocity, the turns g A it had commanded), the residual g u it then held, and
the CLM's next readings (the labels; ``null`` where contact ended). Nothing in a sample is the
simulator's truth, and a file that carries a field this module does not know is refused.

Per frame k ahead, least squares (with a small ridge) of s_{t+k} - s_t on
``design_row(features(...), g u)``: the drift and the turn's gain, each linear in the state.
Scored on the scenes it left out (``val_fraction`` of them, drawn with a fixed seed), then
refitted on every sample for the model that ships.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from workstation.control.pfc import FEATURES, TurnModel, design_row, features

SAMPLE_KEYS = {"scene", "e_t", "v_t", "s_ref", "s_t", "gu_history", "gu", "after"}
FILE_KEYS = {"seed", "repeats", "zones", "horizon", "residual", "max_level", "samples"}


class SamplesError(ValueError):
    """A samples file that cannot be fitted on; the message names the file and the cause."""


@dataclass(frozen=True)
class Samples:
    rows: list[dict[str, Any]]  # each with "scene" made unique across files ("seed:zone:repeat")
    horizon: int
    residual: bool
    files: list[dict[str, Any]]  # each file's path and what recorded it (seed, repeats, zones)


def load_samples(paths: Sequence[Path]) -> Samples:
    """Read and check ``studies/turn_model.py record`` files (one horizon, one mode)."""
    rows: list[dict[str, Any]] = []
    horizons, modes = set(), set()
    files = []
    for path in paths:
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise SamplesError(f"{path}: cannot read: {exc}") from None
        if not isinstance(data, dict) or not isinstance(data.get("samples"), list):
            raise SamplesError(f"{path}: expected an object with a 'samples' list")
        unknown = set(data) - FILE_KEYS
        if unknown:
            raise SamplesError(f"{path}: unknown fields {sorted(unknown)} (a sample holds rig signals only)")
        horizon = data.get("horizon")
        if not isinstance(horizon, int) or horizon < 1:
            raise SamplesError(f"{path}: 'horizon' must be a positive integer")
        horizons.add(horizon)
        modes.add(bool(data.get("residual", False)))
        recorded = {k: data[k] for k in ("seed", "repeats", "zones", "residual", "max_level") if k in data}
        files.append({"path": str(path), "samples": len(data["samples"]), **recorded})
        for i, s in enumerate(data["samples"]):
            where = f"{path}: sample {i}"
            if not isinstance(s, dict) or set(s) != SAMPLE_KEYS:
                raise SamplesError(f"{where}: expected exactly the fields {sorted(SAMPLE_KEYS)}")
            after = s["after"]
            if not isinstance(after, list) or len(after) != horizon:
                raise SamplesError(f"{where}: 'after' must list {horizon} readings "
                                   "(null where contact ended)")
            try:
                numbers = [float(s[k]) for k in ("e_t", "v_t", "s_ref", "s_t", "gu")]
                numbers += [float(v) for v in s["gu_history"]]
                numbers += [float(v) for v in after if v is not None]
            except (TypeError, ValueError):
                raise SamplesError(f"{where}: expected numbers") from None
            if not np.all(np.isfinite(numbers)):
                raise SamplesError(f"{where}: a value is not finite")
            rows.append({**s, "scene": f"{data.get('seed')}:{s['scene']}"})
    if len(horizons) > 1:
        raise SamplesError(f"the files were recorded with different horizons {sorted(horizons)}")
    if len(modes) > 1:
        raise SamplesError("some files held turns on top of PD (--residual), some in place of it")
    if not rows:
        raise SamplesError("no samples")
    return Samples(rows, horizons.pop(), modes.pop(), files)


def _solve(x: np.ndarray, y: np.ndarray, ridge: float) -> np.ndarray:
    return np.linalg.solve(x.T @ x + ridge * len(y) * np.eye(x.shape[1]), x.T @ y)


def fit_turn(samples: Samples, ridge: float = 1e-6, val_fraction: float = 0.2,
             seed: int = 0) -> tuple[TurnModel, dict[str, Any]]:
    """The turn model on every sample, and its report: R^2 per frame ahead on the left-out
    scenes (fitted without them) and the turn's gain at the mean state."""
    if not 0.0 < val_fraction < 1.0 or not ridge >= 0:
        raise ValueError("val_fraction must be in (0, 1), ridge >= 0")
    rows = samples.rows
    scenes = sorted({s["scene"] for s in rows})
    if len(scenes) < 2:
        raise ValueError("need samples from at least 2 scenes (some are left out to score the fit)")
    rng = np.random.default_rng(seed)
    left_out = set(rng.choice(scenes, size=max(1, round(len(scenes) * val_fraction)), replace=False))
    phi = np.stack([features(s["e_t"], s["v_t"], s["s_ref"], s["gu_history"]) for s in rows])
    x = np.stack([design_row(p, s["gu"]) for p, s in zip(phi, rows, strict=True)])
    after = np.array([[np.nan if v is None else v - s["s_t"] for v in s["after"]] for s in rows])
    is_val = np.array([s["scene"] in left_out for s in rows])
    n_min = x.shape[1] + 1
    weights = np.zeros((samples.horizon, x.shape[1]))
    r2: list[float | None] = []
    for k in range(samples.horizon):
        ok = np.isfinite(after[:, k])
        train, val = ok & ~is_val, ok & is_val
        if ok.sum() < n_min:
            raise ValueError(f"only {int(ok.sum())} samples still in contact {k + 1} frames ahead; "
                             f"need {n_min}")
        if train.sum() >= n_min and val.sum() >= 2:
            w = _solve(x[train], after[train, k], ridge)
            yv = after[val, k]
            resid = yv - x[val] @ w
            r2.append(float(1 - np.sum(resid ** 2) / max(float(np.sum((yv - yv.mean()) ** 2)), 1e-12)))
        else:
            r2.append(None)
        weights[k] = _solve(x[ok], after[ok, k], ridge)
    n = len(FEATURES)
    mean_phi = phi.mean(axis=0)
    gain = [float(weights[k, n:] @ mean_phi) for k in range(samples.horizon)]
    report = {"samples": len(rows), "scenes": len(scenes), "left_out_scenes": len(left_out),
              "left_out_samples": int(is_val.sum()), "horizon": samples.horizon, "residual": samples.residual,
              "ridge": ridge, "r2_left_out": r2, "gain_at_mean_state": gain, "files": samples.files,
              "labels": "the CLM's readings (no sim truth)"}
    return TurnModel(weights, mean_phi, samples.residual, meta=report), report
