"""Pushes a rig can make to learn what a held turn does: the samples of the PFC's turn model.

    .venv/bin/python studies/turn_model.py record --seed 11 --repeats 40 --out runs/turns-11.json
    tfm-workstation train turn --samples runs/turns-11.json,runs/turns-12.json --out MODEL_FOLDER

``studies/pfc_trials.py`` found that a predictive functional controller beats PD when it
knows what its own turn will do 0.6 s ahead, that one fixed response to the turn is not
enough (the effect depends on the state), and ``studies/action_model.py`` that a linear model
cannot be fitted on the recordings (a servo's turns follow the stem; the random turns are too
small). This makes the data such a model needs, the way a rig can: pushes where the shipped PD
holds the stem and, every so often (after a random 4-20 frames), hands over to a *held* turn of
a random rate for the horizon (36 frames); each hand-over is one sample. With ``--residual`` the
held turn rides on PD's command instead of replacing it (PD keeps the stem; the model learns what
an offset on top of PD does). Everything in a sample is what the controller itself has: its CLM
readings (s_t, s_ref, the velocity), the turns it commanded before, the held rate, and the CLM's
readings over the next frames (the labels). The sim's truth is never read. ``record`` runs them
in the lockstep sim (single stem, linear push, zones 1-3, on a seed that is neither an evaluation
nor the tuning seed); ``tfm-workstation train turn`` (workstation/learning/turn.py) fits the
model workstation/control/pfc.py plans with.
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


def record(args: argparse.Namespace, zones: list[int]) -> int:
    import torch

    from workstation.control.controllers import ControlInput, Controller, ControlOutput
    from workstation.control.pfc import make_pfc
    from workstation.control.stack import load_models, load_stack, load_turn
    from workstation.experiment.config import ExperimentConfig
    from workstation.experiment.results import plan_trials
    from workstation.experiment.runner import run_trial

    torch.set_num_threads(1)
    cfg = ExperimentConfig()
    stack = load_stack(load_models(None))
    turn = load_turn(args.base_pfc) if args.base_pfc is not None else None
    period = 1.0 / cfg.frame_rate_hz
    samples: list[dict[str, Any]] = []

    @dataclass
    class Explorer(Controller):
        """The loop's PD, handing over to a held turn g u = level for ``args.horizon`` frames
        after a random 4-20 frames of PD, again and again while in contact."""

        pd: Any = None
        base: Any = None  # the product's PFC (--base-pfc), in PD's place between hand-overs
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
                self.level = float(self.rng.uniform(-args.max_level, args.max_level))
                self.left = args.horizon
                self.sample = {"scene": self.scene, "e_t": inp.s_t - inp.s_ref, "v_t": v, "s_ref": inp.s_ref,
                               "s_t": inp.s_t, "gu_history": h.gu[-36:], "gu": self.level, "after": []}
                samples.append(self.sample)
            held = self.sample is not None
            if held and self.base is not None:
                raw = inp.sign * self.level
            elif held:
                pd_raw = self.pd.step(inp).raw_rad_s  # (also keeps PD's derivative history)
                raw = inp.sign * self.level + (pd_raw if args.residual else 0.0)
            else:
                self.pd_left -= 1
                raw = (self.base or self.pd).step(inp).raw_rad_s
            action = self._limiter(raw, inp.t_s)
            if held and self.base is not None:
                self.base.observe(inp, action)
            h.gu.append(inp.sign * action)
            return ControlOutput(action, raw, (inp.s_t - inp.s_ref,), True)

    specs = plan_trials(args.seed, ["pd"], ["linear"], ["single"], zones, args.repeats)
    t0 = time.perf_counter()
    for i, sp in enumerate(specs):
        rng = np.random.default_rng([args.seed, sp.zone, sp.repeat, 0x7A])

        def swap(loop: Any, world: Any, motion: Any, rng: Any = rng, sp: Any = sp) -> None:
            base = None if turn is None else make_pfc(replace(loop.controller_config, kind="pfc"), turn)
            loop.controller = Explorer(loop.controller_config, pd=loop.controller, base=base, rng=rng,
                                       scene=f"{sp.zone}:{sp.repeat}")

        run_trial(replace(sp, controller="pd"), cfg, stack, loop_hook=swap)
        if (i + 1) % 10 == 0:
            print(f"{i + 1} / {len(specs)} pushes, {len(samples)} samples ({time.perf_counter() - t0:.0f} s)",
                  flush=True)
    for s in samples:
        s["after"] = (s["after"] + [None] * args.horizon)[:args.horizon]
    args.out.write_text(json.dumps({"seed": args.seed, "repeats": args.repeats, "zones": zones,
                                    "horizon": args.horizon, "residual": args.residual,
                                    "max_level": args.max_level, "samples": samples}) + "\n")
    print(f"{len(samples)} samples from {len(specs)} pushes -> {args.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("record", help="pushes with held turns, in the lockstep sim")
    add_selection(r, repeats=20, seed=None)
    r.add_argument("--horizon", type=int, default=36, help="frames a turn is held")
    r.add_argument("--residual", action="store_true",
                   help="the held turn is added to PD's command (PD keeps the stem), not in place of it")
    r.add_argument("--max-level", type=float, default=1.0, help="held rates uniform in +-this, rad/s")
    r.add_argument("--base-pfc", type=Path, default=None, metavar="FOLDER",
                   help="between hand-overs the product's PFC on this folder's turn model holds the "
                        "stem, not PD (samples from the states PFC drives the finger into)")
    r.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    zones = checked_selection(p, args)
    if not 1 <= args.horizon <= 90:
        p.error("--horizon must be 1..90 frames")
    if not 0.0 < args.max_level <= 1.0:
        p.error("--max-level must be in (0, 1] rad/s (the bridge's limit)")
    if args.base_pfc is not None and args.residual:
        p.error("--residual rides on PD: it does not go with --base-pfc")
    if args.base_pfc is not None and not (args.base_pfc / "turn.json").is_file():
        p.error(f"--base-pfc: {args.base_pfc}: not a model folder with a turn.json")
    if args.seed == 101:
        p.error("--seed 101 is the tuning seed the controllers are scored on: record on another")
    return record(args, zones)


if __name__ == "__main__":
    sys.exit(main())
