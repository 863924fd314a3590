"""What does a held turn do to the stem, as a rig would measure it? Repeated pushes with a yaw step.

    .venv/bin/python studies/yaw_step_response.py --seed 101 --repeats 5 --json runs/step.json

A linear action-conditioned forecast (``studies/pfc_trials.py``) needs the stem's response
to the wrist's turn. Fitted on recorded pushes it is biased or lost in noise
(``studies/action_model.py``: a servo's turns follow the stem, and the open-loop recordings'
small random turns move it less than the CLM's noise), so this measures it the way a rig
can: the same push three times (single stem, linear, zones 1-3, the lockstep sim), in open
loop, then with the residual yaw held at +R and at -R from ``--at`` frames after the
controller first declares contact, for ``--horizon`` frames. The step response is
g (s_k(+R) - s_k(-R)) / 2R per frame k after the step, with s the loop's own CLM reading
(what a rig has; g the controllers' sign, ``stem_shift_sign``), its median and mean over the
pushes; the same from the sim's true s is printed beside it (evaluation only). ``--json``
writes rows that ``studies/pfc_trials.py --step FILE`` reads (``step_median``).

On a rig the three pushes would meet three slightly different stems; in the sim they meet the
same one, so the difference is the turn's alone. It refuses the evaluation seeds.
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
from trial_args import add_selection, check_rate, checked_selection


def aligned(series: list[float | None], start: int, horizon: int) -> np.ndarray:
    """series[start + k] - series[start] for k = 1..horizon (NaN where unknown)."""
    out = np.full(horizon, np.nan)
    if start < 0 or start >= len(series) or series[start] is None:
        return out
    base = float(series[start])  # type: ignore[arg-type]
    for k in range(1, horizon + 1):
        v = series[start + k] if start + k < len(series) else None
        if v is not None:
            out[k - 1] = float(v) - base
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_selection(p, repeats=5)
    p.add_argument("--rate", type=float, default=0.5, help="R, the held residual yaw rate (rad/s)")
    p.add_argument("--at", type=int, default=6, help="frames after the declared contact the step starts")
    p.add_argument("--horizon", type=int, default=36, help="frames the step is held and read")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    zones = checked_selection(p, args)
    check_rate(p, args.rate)
    if not 1 <= args.horizon <= 90 or not 0 <= args.at <= 60:
        p.error("--horizon must be 1..90 frames, --at 0..60")

    import torch

    from workstation.control.controllers import ControlInput, Controller, ControlOutput
    from workstation.control.stack import load_models, load_stack
    from workstation.experiment.config import ExperimentConfig
    from workstation.experiment.results import plan_trials
    from workstation.experiment.runner import run_trial

    torch.set_num_threads(1)
    cfg = ExperimentConfig()
    stack = load_stack(load_models(None))

    @dataclass
    class HeldStep(Controller):
        """Open loop, then g u = ``level`` held from ``args.at`` frames after the declared contact
        for the horizon; it keeps the CLM's s_t and the sim's true s from the step's start."""

        level: float = 0.0
        world: Any = None
        contact_frames: int = 0
        clm: list[float | None] = field(default_factory=list)
        truth: list[float | None] = field(default_factory=list)

        def step(self, inp: ControlInput) -> ControlOutput:
            if self.contact_frames <= args.at:
                if inp.in_contact and inp.s_ref is not None:
                    self.contact_frames += 1
                self._limiter.reset(inp.t_s)
                if self.contact_frames <= args.at:
                    return ControlOutput(0.0, 0.0, (), False)
            held = len(self.clm) <= args.horizon  # the step's frame 0 (its base) then h more
            if held:
                self.clm.append(inp.s_t if inp.in_contact else None)
                truth = self.world.truth()
                self.truth.append(float(truth.s) if truth.in_contact and truth.s is not None else None)
            raw = inp.sign * self.level if held else 0.0
            return ControlOutput(self._limiter(raw, inp.t_s), raw, (), held)

    specs = plan_trials(args.seed, ["open-loop"], ["linear"], ["single"], zones, args.repeats)
    clm_rows: list[np.ndarray] = []
    true_rows: list[np.ndarray] = []
    t0 = time.perf_counter()
    for sp in specs:
        runs: dict[float, HeldStep] = {}
        for level in (args.rate, -args.rate):
            def swap(loop: Any, world: Any, motion: Any, level: float = level,
                     runs: dict[float, HeldStep] = runs) -> None:
                loop.controller = HeldStep(loop.controller_config, level=level, world=world)
                runs[level] = loop.controller

            run_trial(replace(sp, controller="pd"), cfg, stack, loop_hook=swap)
        hi, lo = runs[args.rate], runs[-args.rate]
        if len(hi.clm) < 2 or len(lo.clm) < 2:
            print(f"zone {sp.zone} scene {sp.repeat}: contact declared too late for a step, left out")
            continue
        clm_rows.append((aligned(hi.clm, 0, args.horizon) - aligned(lo.clm, 0, args.horizon))
                        / (2 * args.rate))
        true_rows.append((aligned(hi.truth, 0, args.horizon) - aligned(lo.truth, 0, args.horizon))
                         / (2 * args.rate))
        print(f"zone {sp.zone} scene {sp.repeat}: response at k = 18 / 36: "
              f"CLM {clm_rows[-1][17]:+.4f} / {clm_rows[-1][-1]:+.4f}, "
              f"truth {true_rows[-1][17]:+.4f} / {true_rows[-1][-1]:+.4f} ({time.perf_counter() - t0:.0f} s)",
              flush=True)
    if not clm_rows:
        print("no push declared contact", file=sys.stderr)
        return 1
    clm, truth = np.stack(clm_rows), np.stack(true_rows)
    rows = []
    print(f"\n{len(clm)} pushes, seed {args.seed}, g u = +-{args.rate:g} rad/s held from {args.at} frames "
          "after the declared contact")
    print("| k | ms | step response (CLM), median / mean | (truth, evaluation only), median / mean |")
    print("|---|---|---|---|")
    for k in range(args.horizon):
        c, t = clm[:, k], truth[:, k]
        row = {"k": k + 1, "ms": (k + 1) * 1e3 / cfg.frame_rate_hz,
               "step_median": float(np.nanmedian(c)), "step_mean": float(np.nanmean(c)),
               "truth_median": float(np.nanmedian(t)), "truth_mean": float(np.nanmean(t))}
        rows.append(row)
        if (k + 1) in (1, 5, 10, 14, 18, 24, 30, 36) or k + 1 == args.horizon:
            print(f"| {k + 1} | {row['ms']:.0f} | {row['step_median']:+.5f} / {row['step_mean']:+.5f} | "
                  f"{row['truth_median']:+.5f} / {row['truth_mean']:+.5f} |")
    if args.json:
        args.json.write_text(json.dumps({"seed": args.seed, "repeats": args.repeats, "zones": zones,
                                         "rate": args.rate, "at": args.at, "pushes": len(clm),
                                         "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
