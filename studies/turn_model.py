"""A forecast of what a held turn does to the stem, learned from pushes a rig can make.

    .venv/bin/python studies/turn_model.py record --seed 11 --repeats 20 --out runs/turns.json
    .venv/bin/python studies/turn_model.py fit --samples runs/turns.json --out runs/turn-model.json

``studies/pfc_trials.py`` found that a predictive functional controller beats PD when it
knows what its own turn will do 0.6 s ahead, that one fixed response to the turn is not
enough (the effect depends on the state), and ``studies/action_model.py`` that a linear model
cannot be fitted on the recordings (a servo's turns follow the stem; the random turns are too
small). This makes the data such a model needs, the way a rig can: pushes where the shipped PD
holds the stem and, every so often, hands over to a *held* turn of a random rate for the
horizon (36 frames); each hand-over is one sample. Everything in a sample is what the
controller itself has: its CLM readings (s_t, s_ref, the velocity), the turns it commanded
before, the held rate, and the CLM's readings over the next frames (the labels). The sim's
truth is never read. ``record`` runs them in the lockstep sim (single stem, linear push,
zones 1-3, on a seed that is not an evaluation seed); ``fit`` fits, per frame k ahead,

    s_{t+k} - s_t = w_k . phi + u g (v_k . phi),
    phi = (1, e_t, v_t, s_ref - 0.5, mean g u over the last 6 / 6-18 / 18-36 frames)

(least squares; the turn's effect is linear in the held rate with a gain that depends on the
state), scores it on the scenes it left out (``--val-fraction``) and writes the weights, which
``studies/pfc_trials.py --turn-model FILE`` plans with (row ``turn-pfc``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from trial_args import add_selection, checked_selection

FEATURES = ("one", "e_t", "v_t", "s_ref - 0.5", "gu 0-6", "gu 6-18", "gu 18-36")
BINS = ((0, 6), (6, 18), (18, 36))


def features(e_t: float, v_t: float, s_ref: float, gu_history: list[float]) -> np.ndarray:
    """phi of the module docstring; ``gu_history`` oldest first, the last entry the step before now."""
    past = np.asarray(gu_history[::-1], float)  # past[j] = g u(t - 1 - j)
    means = [float(np.mean(past[a:b])) if len(past) > a else 0.0 for a, b in BINS]
    return np.array([1.0, e_t, v_t, s_ref - 0.5, *means])


def design_row(phi: np.ndarray, gu: float) -> np.ndarray:
    return np.concatenate([phi, gu * phi])


#: What an ablation keeps of the fitted model: everything; the turn's gain at the mean state of
#: the fit for every state (no state dependence); no forecast of the drift (A_k = e_t).
ABLATIONS = ("none", "fixed-gain", "no-drift")


class ControllerHistory:
    """What a learned forecast keeps of the loop while in contact: the CLM's s_t per control
    step (``s``) and the turns g u the controller commanded (``gu``), oldest first; the
    controller appends to both and resets them when contact ends."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.s: list[float] = []
        self.gu: list[float] = []

    def reset(self) -> None:
        self.s, self.gu = [], []

    def velocity(self) -> float | None:
        """The CLM's velocity (s_t - s_{t-2}) / 2T, or None while s_{t-2} is not known."""
        if len(self.s) < 3:
            return None
        return (self.s[-1] - self.s[-3]) / (2 * self.period_s)


class TurnForecast(ControllerHistory):
    """The fitted model in the loop: e_k(u) for a candidate u held from now (k = 1..H)."""

    def __init__(self, model: dict[str, Any], period_s: float, ablation: str = "none") -> None:
        if ablation not in ABLATIONS:
            raise ValueError(f"ablation must be one of {ABLATIONS}, got {ablation!r}")
        super().__init__(period_s)
        self.w = np.asarray(model["weights"], float)  # (H, 2 * len(FEATURES))
        self.mean_phi = np.asarray(model.get("mean_phi", np.zeros(len(FEATURES))), float)
        self.ablation = ablation

    def errors(self, e_t: float, s_ref: float, sign: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(A, B): e_k(u) = A_k + u B_k, or None while s_{t-2} is not known."""
        v = self.velocity()
        if v is None:
            return None
        phi = features(e_t, v, s_ref, self.gu)
        n = len(phi)
        drift = np.zeros(len(self.w)) if self.ablation == "no-drift" else self.w[:, :n] @ phi
        gain = self.w[:, n:] @ (self.mean_phi if self.ablation == "fixed-gain" else phi)
        return e_t + drift, sign * gain


def record(args: argparse.Namespace, zones: list[int]) -> int:
    import torch

    from workstation.control.controllers import ControlInput, Controller, ControlOutput
    from workstation.control.stack import load_models, load_stack
    from workstation.experiment.config import ExperimentConfig
    from workstation.experiment.results import plan_trials
    from workstation.experiment.runner import run_trial

    torch.set_num_threads(1)
    cfg = ExperimentConfig()
    stack = load_stack(load_models(None))
    period = 1.0 / cfg.frame_rate_hz
    samples: list[dict[str, Any]] = []

    @dataclass
    class Explorer(Controller):
        """The loop's PD, handing over to a held turn g u = level for ``args.horizon`` frames
        after a random 4-20 frames of PD, again and again while in contact."""

        pd: Any = None
        rng: Any = None
        scene: str = ""
        history: ControllerHistory = field(default_factory=lambda: ControllerHistory(period))
        pd_left: int = 0
        sample: dict[str, Any] | None = None  # the hand-over being held, its labels still coming
        level: float = 0.0  # its held g u
        left: int = 0  # frames of it still to hold

        def step(self, inp: ControlInput) -> ControlOutput:
            h = self.history
            if not inp.in_contact or inp.s_t is None or inp.s_ref is None:
                if self.sample is not None:
                    self.sample["after"] += [None] * self.left
                    self.sample = None
                h.reset()
                self.pd_left = int(self.rng.integers(4, 21))
                out = self.pd.step(inp)
                self._limiter.reset(inp.t_s)
                return out
            if self.sample is not None:
                self.sample["after"].append(inp.s_t)
                self.left -= 1
                if self.left <= 0:
                    self.sample = None
                    self.pd_left = int(self.rng.integers(4, 21))
            h.s.append(inp.s_t)
            v = h.velocity()
            if self.sample is None and self.pd_left <= 0 and v is not None:
                self.level = float(self.rng.uniform(-1.0, 1.0))
                self.left = args.horizon
                self.sample = {"scene": self.scene, "e_t": inp.s_t - inp.s_ref, "v_t": v, "s_ref": inp.s_ref,
                               "s_t": inp.s_t, "gu_history": h.gu[-36:], "gu": self.level, "after": []}
                samples.append(self.sample)
            if self.sample is not None:
                raw = inp.sign * self.level
                self.pd.step(inp)  # keeps PD's derivative history for the hand-back
            else:
                self.pd_left -= 1
                raw = self.pd.step(inp).raw_rad_s
            action = self._limiter(raw, inp.t_s)
            h.gu.append(inp.sign * action)
            return ControlOutput(action, raw, (inp.s_t - inp.s_ref,), True)

    specs = plan_trials(args.seed, ["pd"], ["linear"], ["single"], zones, args.repeats)
    t0 = time.perf_counter()
    for i, sp in enumerate(specs):
        rng = np.random.default_rng([args.seed, sp.zone, sp.repeat, 0x7A])

        def swap(loop: Any, world: Any, motion: Any, rng: Any = rng, sp: Any = sp) -> None:
            loop.controller = Explorer(loop.controller_config, pd=loop.controller, rng=rng,
                                       scene=f"{sp.zone}:{sp.repeat}")

        run_trial(replace(sp, controller="pd"), cfg, stack, loop_hook=swap)
        if (i + 1) % 10 == 0:
            print(f"{i + 1} / {len(specs)} pushes, {len(samples)} samples ({time.perf_counter() - t0:.0f} s)",
                  flush=True)
    for s in samples:
        s["after"] = (s["after"] + [None] * args.horizon)[:args.horizon]
    args.out.write_text(json.dumps({"seed": args.seed, "repeats": args.repeats, "zones": zones,
                                    "horizon": args.horizon, "samples": samples}) + "\n")
    print(f"{len(samples)} samples from {len(specs)} pushes -> {args.out}")
    return 0


def fit(args: argparse.Namespace, p: argparse.ArgumentParser) -> int:
    samples: list[dict[str, Any]] = []
    horizons = set()
    for path in args.samples:
        data = json.loads(path.read_text())
        samples += [{**s, "scene": f"{data['seed']}:{s['scene']}"} for s in data["samples"]]
        horizons.add(int(data["horizon"]))
    if len(horizons) != 1:
        p.error(f"--samples: the files were recorded with different horizons {sorted(horizons)}")
    horizon = horizons.pop()
    scenes = sorted({s["scene"] for s in samples})
    rng = np.random.default_rng(0)
    val_scenes = set(rng.choice(scenes, size=max(1, round(len(scenes) * args.val_fraction)), replace=False))
    phi = np.stack([design_row(features(s["e_t"], s["v_t"], s["s_ref"], s["gu_history"]), s["gu"])
                    for s in samples])
    after = np.array([[np.nan if v is None else v - s["s_t"] for v in s["after"]] for s in samples])
    is_val = np.array([s["scene"] in val_scenes for s in samples])
    weights = np.zeros((horizon, phi.shape[1]))
    r2 = []
    for k in range(horizon):
        ok = np.isfinite(after[:, k])
        tr, va = ok & ~is_val, ok & is_val
        x, y = phi[tr], after[tr, k]
        weights[k] = np.linalg.solve(x.T @ x + args.ridge * len(y) * np.eye(x.shape[1]), x.T @ y)
        yv = after[va, k]
        resid = yv - phi[va] @ weights[k]
        r2.append(float(1 - np.sum(resid ** 2) / max(np.sum((yv - yv.mean()) ** 2), 1e-12)))
    n = len(FEATURES)
    print(f"{len(samples)} samples ({int((~is_val).sum())} fitted, {int(is_val.sum())} on {len(val_scenes)} "
          f"left-out scenes)")
    print("| k | ms | R^2 on the left-out scenes | the turn's gain at the mean state (per rad/s of g u) |")
    print("|---|---|---|---|")
    mean_phi = phi[:, :n].mean(axis=0)
    for k in (5, 10, 18, 27, 36):
        if k <= horizon:
            print(f"| {k} | {k * 1e3 / 60:.0f} | {r2[k - 1]:.3f} | {weights[k - 1, n:] @ mean_phi:+.4f} |")
    # refit on every sample for the model that runs
    for k in range(horizon):
        ok = np.isfinite(after[:, k])
        x, y = phi[ok], after[ok, k]
        weights[k] = np.linalg.solve(x.T @ x + args.ridge * len(y) * np.eye(x.shape[1]), x.T @ y)
    out = {"features": FEATURES, "horizon": horizon, "samples": [str(s) for s in args.samples],
           "r2_left_out": r2, "weights": weights.tolist(), "mean_phi": mean_phi.tolist()}
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("record", help="pushes with held turns, in the lockstep sim")
    add_selection(r, repeats=20, seed=None)
    r.add_argument("--horizon", type=int, default=36, help="frames a turn is held")
    r.add_argument("--out", type=Path, required=True)
    f = sub.add_parser("fit", help="fit the forecast on recorded samples")
    f.add_argument("--samples", required=True, help="comma-separated files of `record`")
    f.add_argument("--ridge", type=float, default=1e-6)
    f.add_argument("--val-fraction", type=float, default=0.2)
    f.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    if args.command == "record":
        zones = checked_selection(p, args)
        if not 1 <= args.horizon <= 90:
            p.error("--horizon must be 1..90 frames")
        if args.seed == 101:
            p.error("--seed 101 is the tuning seed the controllers are scored on: record on another")
        return record(args, zones)
    args.samples = [Path(s) for s in args.samples.split(",") if s]
    missing = [str(s) for s in args.samples if not s.is_file()]
    if not args.samples or missing:
        p.error(f"--samples: no such file: {', '.join(missing) or '(none given)'}")
    if not 0.0 < args.val_fraction < 1.0 or args.ridge < 0:
        p.error("--val-fraction must be in (0, 1), --ridge >= 0")
    return fit(args, p)


if __name__ == "__main__":
    sys.exit(main())
