"""Would a forecast of the controller's *own* turn beat PD? Predictive functional control on an
action-conditioned forecast: perfect (the sim rolled forward under candidate yaw rates) or learned.

    .venv/bin/python studies/pfc_trials.py --seed 101 --repeats 5 --json runs/pfc.json

d-FPC (thesis eq. 4.1-4.2) reads a forecast of the *uncorrected* future; on the membrane plant
even a perfect one (the ``dfpc-oracle`` rows) is level with PD, and a longer look at the
uncorrected future is worse (docs/experiments.md). What the controller's turn does to the stem
shows only 0.3-0.6 s ahead (``studies/action_effect.py``), so a law that uses a forecast to
plan its own action needs the forecast conditioned on that action. This is the upper bound of
such a design: Richalet's predictive functional control with a constant-input basis, on the
oracle. At every control step in contact (every ``--every``-th, the choice held between) the
world is rolled forward ``--horizon`` frames once per candidate residual yaw rate u (held from
now; workstation/experiment/oracle.py), anchored on the CLM's s_t as the oracle rows are:
e_k(u) = s_t + (s_k(u) - s_now) - s_ref. The law takes the u whose predicted error is
closest, at the coincidence points k in ``--points``, to a reference trajectory that brings
today's error e_t = s_t - s_ref back to zero with time constant ``--tau``:

    J(u) = sum_k (e_k(u) - e_t exp(-t_k / tau))^2 + w * sum_k (rate_k(u) T)^2

(``--rate-weight`` w penalises a predicted slide, T the frame period), refined by a parabola
through the best grid point and its neighbours, then through the controllers' own saturation
and rate limit. Contact detection, s_t and s_ref are the shipped folder's, exactly as PD's.
PD and open loop run on the same scenes, and the table pairs the law against PD.

The same law runs on three other forecasts of e_k(u), each a row of its own: ``--step FILE``
(``oracle-step-pfc``) the oracle's uncorrected future plus u g times a fixed step response
(``studies/action_effect.py`` or ``studies/yaw_step_response.py`` JSON; one file, or three for
zones 1-3 picked by s_ref); ``--linear FILE`` (``linear-pfc``) the linear forecast of
``studies/action_model.py``; ``--turn-model FOLDER`` (``turn-pfc``) the product's own PFC
(workstation/control/pfc.py, ``kind = "pfc"`` or an ablation, ``--turn-ablation``) on that model
folder's turn model (``tfm-workstation train turn``), with this script's settings. The last two
read only what the controller has: its CLM readings and the turns it commanded.

A design diagnostic: it refuses the evaluation seeds of workstation/experiment/seeds.toml. The
oracle rows need the sim's truth, so they cannot ship; they bound what a learned
action-conditioned model could give.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from trial_args import add_selection, checked_selection
from turn_model import ControllerHistory

from workstation.control.pfc import parabola_min


def _floats(text: str, name: str, p: argparse.ArgumentParser) -> list[float]:
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        p.error(f"--{name}: expected comma-separated numbers, got {text!r}")
    if not values or not all(math.isfinite(v) for v in values):
        p.error(f"--{name}: expected finite numbers, got {text!r}")
    return values


class LinearForecast(ControllerHistory):
    """The linear action-conditioned forecast of ``studies/action_model.py`` (rig signals
    only): e_k(u) = A_k + g u B_k, from s_t, the CLM's velocity and the turns commanded."""

    def __init__(self, coef: dict[str, Any], period_s: float) -> None:
        super().__init__(period_s)
        self.alpha = np.asarray(coef["alpha"], float)
        self.c = np.asarray(coef["c"], float)
        self.h = np.asarray(coef["h"], float)
        self.step = np.cumsum(np.concatenate([self.h, np.zeros(max(0, len(self.alpha) - len(self.h)))]))

    def errors(self, e_t: float, s_ref: float, sign: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(A, B): e_k(u) = A_k + u B_k, k = 1..H, or None while s_{t-2} is not known."""
        v = self.velocity()
        if v is None:
            return None
        horizon, memory = len(self.alpha), len(self.h)
        past = np.zeros(memory + horizon)  # past[j] = g u(t - 1 - j)
        n = min(len(self.gu), len(past))
        if n:
            past[:n] = np.asarray(self.gu[::-1][:n])
        a = e_t + self.alpha * v + self.c
        m = np.arange(1, memory + 1)
        for k in range(1, horizon + 1):
            later = m > k  # inputs before now that reach t + k
            a[k - 1] += float(np.sum(self.h[later] * past[m[later] - k - 1])
                              - np.sum(self.h * past[m - 1]))
        return a, sign * self.step[:horizon]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_selection(p, repeats=5)
    p.add_argument("--horizon", type=int, default=36, help="frames rolled forward (default 36, 0.6 s)")
    p.add_argument("--points", default="18,27,36", help="coincidence points, frames ahead (default 18,27,36)")
    p.add_argument("--candidates", default="-1,-0.5,-0.25,0,0.25,0.5,1",
                   help="residual yaw rates tried, rad/s (within the bridge's limit of 1)")
    p.add_argument("--tau", type=float, default=0.2, help="reference trajectory's time constant, s")
    p.add_argument("--rate-weight", type=float, default=0.0, help="w, the weight of a predicted slide")
    p.add_argument("--every", type=int, default=2, help="choose every N-th control step, hold between")
    p.add_argument("--baselines", default="open-loop,pd", help="rows run beside it on the same scenes")
    p.add_argument("--latency-ms", type=float, default=7.5,
                   help="sim-time latency of every row's command (default 7.5, the evaluated d-FPC's)")
    p.add_argument("--linear", type=Path, default=None,
                   help="a linear forecast (studies/action_model.py --out): adds the row linear-pfc")
    p.add_argument("--step", default=None,
                   help="studies/action_effect.py --json FILE (or three, one per zone, comma-separated): "
                        "adds the row oracle-step-pfc, the oracle's uncorrected future plus that fixed step "
                        "response per rad/s (per zone: the one of the zone s_ref lies in)")
    p.add_argument("--turn-model", type=Path, default=None, metavar="FOLDER",
                   help="a model folder with a turn model (tfm-workstation train turn): adds turn-pfc, "
                        "the product's PFC on it with this script's settings")
    p.add_argument("--turn-ablation", choices=("pfc", "pfc-fixed-gain", "pfc-no-drift"), default="pfc",
                   help="turn-pfc as the kind pfc, or its ablations: the turn's gain at the fit's mean "
                        "state for every state (pfc-fixed-gain), no drift forecast (pfc-no-drift)")
    p.add_argument("--no-oracle", action="store_true", help="leave the (slow) oracle-pfc row out")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    zones = checked_selection(p, args)
    try:
        points = [int(k) for k in args.points.split(",")]
    except ValueError:
        p.error(f"--points: expected comma-separated frames, got {args.points!r}")
    if not 1 <= args.horizon <= 90:
        p.error("--horizon must be 1..90 frames")
    if not points or not all(1 <= k <= args.horizon for k in points):
        p.error(f"--points must lie in 1..{args.horizon}")
    candidates = _floats(args.candidates, "candidates", p)
    if len(candidates) < 3 or not all(-1.0 <= u <= 1.0 for u in candidates) or 0.0 not in candidates:
        p.error("--candidates: at least 3 rates in [-1, 1] rad/s, 0 among them")
    if args.tau <= 0 or args.rate_weight < 0 or args.every < 1 or args.latency_ms < 0:
        p.error("--tau must be > 0, --rate-weight and --latency-ms >= 0, --every >= 1")
    if args.linear is not None and not args.linear.is_file():
        p.error(f"--linear: {args.linear}: no such file")
    step_files = [Path(f) for f in (args.step or "").split(",") if f]
    if len(step_files) not in (0, 1, 3) or not all(f.is_file() for f in step_files):
        p.error(f"--step: one file or three (zones 1, 2, 3) that exist, got {args.step!r}")
    if args.turn_model is not None and not (args.turn_model / "turn.json").is_file():
        p.error(f"--turn-model: {args.turn_model}: not a model folder with a turn.json")
    if args.no_oracle and args.linear is None and args.step is None and args.turn_model is None:
        p.error("--no-oracle leaves no PFC row: give --linear, --step or --turn-model FILE")
    baselines = [b for b in args.baselines.split(",") if b]
    if not set(baselines) <= {"open-loop", "pd", "dfpc", "dfpc-oracle"}:
        p.error("--baselines: rows of open-loop, pd, dfpc, dfpc-oracle")

    import torch

    from workstation.control.controllers import ControlInput, Controller, ControlOutput
    from workstation.control.pfc import make_pfc
    from workstation.control.stack import load_models, load_stack, load_turn
    from workstation.experiment.analysis import standard_error
    from workstation.experiment.config import ExperimentConfig
    from workstation.experiment.oracle import OracleForwardModel
    from workstation.experiment.results import plan_trials
    from workstation.experiment.runner import run_trial
    from workstation.sim.scene import ZONE_S_RANGES

    torch.set_num_threads(1)
    cfg = ExperimentConfig()
    stack = load_stack(load_models(None))
    period = 1.0 / cfg.frame_rate_hz
    grid = np.array(sorted(candidates))
    idx = np.array(points) - 1

    @dataclass
    class PFC(Controller):
        """PFC on an action-conditioned forecast (see the module docstring); built per trial by
        ``swap`` below with the oracle, the linear forecast or the turn model."""

        name: str = "pfc"
        oracle: Any = None
        learned: Any = None  # a LinearForecast
        response: dict[int, np.ndarray] | None = None  # zone -> a fixed step response
        choices: int = field(default=0)
        _held: float = field(default=0.0)
        _n: int = field(default=0)

        def reset(self) -> None:
            super().reset()
            self._held, self._n = 0.0, 0
            if self.learned is not None:
                self.learned.reset()

        def step(self, inp: ControlInput) -> ControlOutput:
            if not inp.in_contact or inp.s_t is None or inp.s_ref is None:
                self._limiter.reset(inp.t_s)
                self._held, self._n = 0.0, 0
                if self.learned is not None:
                    self.learned.reset()
                return ControlOutput(0.0, 0.0, (), False)
            if self.learned is not None:
                self.learned.s.append(inp.s_t)
            if self._n % args.every == 0:
                self._held = self._choose(inp)
            self._n += 1
            action = self._limiter(self._held, inp.t_s)
            if self.learned is not None:
                self.learned.gu.append(inp.sign * action)
            return ControlOutput(action, self._held, (inp.s_t - inp.s_ref,), True)

        def _forecast(self, inp: ControlInput) -> Callable[[float], np.ndarray] | None:
            """u -> e_k(u), k = 1..H, the stem's predicted error under a residual yaw u held
            from now; None when there is nothing to forecast with."""
            assert inp.s_t is not None and inp.s_ref is not None
            s_t, e_t = inp.s_t, inp.s_t - inp.s_ref
            if self.learned is not None:
                ab = self.learned.errors(e_t, inp.s_ref, inp.sign)
                return None if ab is None else (lambda u: ab[0] + u * ab[1])
            now_ns = round(inp.t_s * 1e9)

            def rolled(u: float) -> np.ndarray | None:
                s_now, future = self.oracle.future_s(now_ns, u)
                if s_now is None or not np.all(np.isfinite(future)):
                    return None  # the truth lost the stem
                return np.asarray(s_t + (future - s_now) - inp.s_ref, float)

            if self.response is None:
                return rolled  # type: ignore[return-value]
            free = rolled(0.0)
            zone = next((z for z, (lo, hi) in ZONE_S_RANGES.items() if lo <= inp.s_ref < hi),
                        1 if inp.s_ref >= 0.55 else 2)
            step = inp.sign * self.response[zone]
            return None if free is None else (lambda u: free + u * step)

        def _choose(self, inp: ControlInput) -> float:
            assert inp.s_t is not None and inp.s_ref is not None
            forecast = self._forecast(inp)
            if forecast is None:
                return self._held  # nothing to forecast with: keep what was chosen
            e_t = inp.s_t - inp.s_ref
            t_k = (idx + 1) * inp.period_s
            target = e_t * np.exp(-t_k / args.tau)
            costs = []
            for u in grid:
                e = forecast(float(u))
                if e is None:
                    return self._held
                rate = np.diff(np.concatenate([[e_t], e]))
                costs.append(float(np.sum((e[idx] - target) ** 2) + args.rate_weight * np.sum(rate ** 2)))
            self.choices += 1
            return parabola_min(grid, np.array(costs))

    def read_step(path: Path) -> np.ndarray:
        rows_in = json.loads(path.read_text())["rows"]
        response = np.array([r["step_median"] for r in rows_in], float)
        if len(response) < args.horizon:
            p.error(f"--step: {path} has {len(response)} horizon steps, fewer than --horizon")
        return response[:args.horizon]

    # one step response for every stem, or one per zone of the finger (ZONE_S_RANGES), picked by
    # where the CLM saw the stem first touch (s_ref): a rig knows that
    step_response: dict[int, np.ndarray] | None = None
    if step_files:
        responses = [read_step(f) for f in step_files]
        step_response = {z: responses[0 if len(responses) == 1 else z - 1] for z in (1, 2, 3)}

    coef = json.loads(args.linear.read_text()) if args.linear else None
    turn = load_turn(args.turn_model) if args.turn_model else None
    if turn is not None and max(points) > turn.horizon:
        p.error(f"--points must lie within the turn model's horizon ({turn.horizon})")
    if coef is not None and max(points) > len(coef["alpha"]):
        p.error(f"--points must lie within the linear forecast's horizon ({len(coef['alpha'])})")

    def hook_for(row: str) -> Callable[[Any, Any, Any], None]:
        """The loop hook that puts the row's PFC in the trial's loop."""

        def swap(loop: Any, world: Any, motion: Any) -> None:
            if row == "turn-pfc":
                loop.controller = make_pfc(replace(
                    loop.controller_config, kind=args.turn_ablation, pfc_candidates=tuple(grid.tolist()),
                    pfc_points=tuple(points), pfc_tau_s=args.tau, pfc_rate_weight=args.rate_weight,
                    pfc_every=args.every), turn)
                return
            if row == "linear-pfc":
                loop.controller = PFC(loop.controller_config, learned=LinearForecast(coef or {}, period))
                return
            oracle = OracleForwardModel(world, motion, args.horizon, cfg.frame_rate_hz, None, cfg.robot_id)
            loop.controller = PFC(loop.controller_config, oracle=oracle,
                                  response=step_response if row == "oracle-step-pfc" else None)

        return swap

    rows = [*baselines, *([] if args.no_oracle else ["oracle-pfc"]),
            *(["oracle-step-pfc"] if step_response is not None else []), *(["linear-pfc"] if coef else []),
            *(["turn-pfc"] if turn else [])]
    specs = plan_trials(args.seed, ["pd"], ["linear"], ["single"], zones, args.repeats)
    out: dict[str, dict[tuple[int, int], tuple[float, float]]] = {r: {} for r in rows}
    t0 = time.perf_counter()
    for sp in specs:
        for row in rows:
            pfc = row.endswith("-pfc")
            r = run_trial(replace(sp, controller="pd" if pfc else row), cfg, stack,
                          latency_ms=args.latency_ms, loop_hook=hook_for(row) if pfc else None)
            out[row][(sp.zone, sp.repeat)] = (r.metrics.max_disp, float(r.metrics.slips))
        print(f"zone {sp.zone} scene {sp.repeat}: " + ", ".join(
            f"{row} {out[row][(sp.zone, sp.repeat)][0]:.3f}/{out[row][(sp.zone, sp.repeat)][1]:.0f}"
            for row in rows) + f" ({time.perf_counter() - t0:.0f} s)", flush=True)

    print(f"\nseed {args.seed}, {args.repeats} scenes a zone, horizon {args.horizon}, points {points}, "
          f"tau {args.tau:g} s, rate weight {args.rate_weight:g}, every {args.every}, "
          f"candidates {grid.tolist()}, latency {args.latency_ms:g} ms")
    print("| row | max disp. " + " / ".join(f"z{z}" for z in zones) + " | slips " +
          " / ".join(f"z{z}" for z in zones) + " |")
    print("|---|---|---|")
    table: dict[str, Any] = {}
    for row in rows:
        disp = [np.mean([v[0] for (z, _), v in out[row].items() if z == zone]) for zone in zones]
        slp = [np.mean([v[1] for (z, _), v in out[row].items() if z == zone]) for zone in zones]
        table[row] = {"max_disp": [float(d) for d in disp], "slips": [float(s) for s in slp]}
        print(f"| {row} | " + " / ".join(f"{d:.3f}" for d in disp) + " | " +
              " / ".join(f"{s:.1f}" for s in slp) + " |")
    paired: dict[str, Any] = {}
    laws = [row for row in rows if row.endswith("-pfc")]
    for law, base in ((law, b) for law in laws for b in baselines if b != "open-loop"):
        cells = []
        for zone in zones:
            keys = [k for k in out[law] if k[0] == zone]
            dd = [out[law][k][0] - out[base][k][0] for k in keys]
            ds = [out[law][k][1] - out[base][k][1] for k in keys]
            cells.append({"zone": zone, "max_disp_diff": float(np.mean(dd)),
                          "max_disp_diff_se": standard_error(dd), "slips_diff": float(np.mean(ds)),
                          "slips_diff_se": standard_error(ds)})
        paired[f"{law} - {base}"] = cells
        print(f"| {law} - {base}, paired | " + " / ".join(
            f"{c['max_disp_diff']:+.3f} ± {c['max_disp_diff_se']:.3f}" for c in cells) + " | " + " / ".join(
            f"{c['slips_diff']:+.1f} ± {c['slips_diff_se']:.1f}" for c in cells) + " |")
    print(f"({time.perf_counter() - t0:.0f} s)")
    if args.json:
        args.json.write_text(json.dumps({"seed": args.seed, "repeats": args.repeats, "zones": zones,
                                         "settings": {k: str(v) if isinstance(v, Path) else v
                                                      for k, v in vars(args).items() if k != "json"},
                                         "rows": table, "paired": paired,
                                         "trials": {row: {f"{z}:{r}": v for (z, r), v in out[row].items()}
                                                    for row in rows}}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
