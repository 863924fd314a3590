"""What a reviewer asks of the tables: paired differences, gamma sensitivity, a robustness sweep.

- **Paired differences.** Every controller meets the same scenes (results.plan_trials), so a
  comparison of A against B is the mean over scenes of A's metric minus B's on the same scene,
  with its standard error (std of the differences, ddof = 1, over sqrt(n)): far tighter than two
  independent means, because the scene-to-scene spread cancels. Negative = A lower (better).
- **Gamma sensitivity.** Slip instances at several thresholds, rescored from the trials'
  stored ground-truth traces (metrics.trial_metrics), so no trial runs again.
- **Robustness sweep.** The same summaries per plant variant (workstation/experiment/plant.py),
  and whether the ordering d-FPC < PD < open loop holds in both metrics there.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np

from workstation.experiment.metrics import standard_error, trial_metrics
from workstation.experiment.results import CONTROLLERS, PFC_ROWS, THESIS_CHAIN, TrialResult

GAMMAS = (0.05, 0.1, 0.2, 0.3)  # /s; 0.1 is the project's gamma (metrics.GAMMA_PER_S)
Metric = Callable[[TrialResult], float]
CellKey = tuple[str, str, str, int]  # variant, trajectory, scene, zone


def max_disp(r: TrialResult) -> float:
    return r.metrics.max_disp


def slips(r: TrialResult) -> float:
    return float(r.metrics.slips)


def slips_at(gamma: float) -> Metric:
    def metric(r: TrialResult) -> float:
        return float(trial_metrics(r.t_s, r.s_true, r.action_rad_s, gamma_per_s=gamma).slips)
    return metric


def present(results: Iterable[TrialResult]) -> list[str]:
    """The rows that ran, in table order."""
    names = {r.spec.controller for r in results}
    return [c for c in CONTROLLERS if c in names]


def comparisons(controllers: Sequence[str]) -> list[tuple[str, str]]:
    """The pairs every table shows: PD against open loop, d-FPC against PD, d-FPC against
    every other row (its ablations, the thesis's chain, the oracle), the thesis's chain
    against PD (the chain may run on its own folder, in a run of its own beside PD), and PFC
    against PD, d-FPC and its own ablations."""
    out = []
    if "pd" in controllers and "open-loop" in controllers:
        out.append(("pd", "open-loop"))
    if "dfpc" in controllers:
        out += [("dfpc", c) for c in controllers if c not in ("dfpc", "open-loop") and c not in PFC_ROWS]
        if "pd" not in controllers and "open-loop" in controllers:
            out.append(("dfpc", "open-loop"))
    if THESIS_CHAIN in controllers and "pd" in controllers:
        out.append((THESIS_CHAIN, "pd"))
    if "pfc" in controllers:
        out += [("pfc", c) for c in ("pd", "dfpc", "pfc-fixed-gain", "pfc-no-drift") if c in controllers]
        if "pd" not in controllers and "open-loop" in controllers:
            out.append(("pfc", "open-loop"))
    return out


def paired(results: Sequence[TrialResult], a: str, b: str, metric: Metric) -> tuple[int, float, float]:
    """(n scenes, mean of a - b, its standard error) over the scenes both ran."""
    by_a = {r.spec.scene_key: metric(r) for r in results if r.spec.controller == a}
    by_b = {r.spec.scene_key: metric(r) for r in results if r.spec.controller == b}
    diffs = [by_a[k] - by_b[k] for k in by_a if k in by_b]
    if not diffs:
        return 0, math.nan, math.nan
    return len(diffs), float(np.mean(diffs)), standard_error(diffs)


def _cells(results: Iterable[TrialResult]) -> dict[CellKey, list[TrialResult]]:
    cells: dict[CellKey, list[TrialResult]] = {}
    for r in results:
        s = r.spec
        cells.setdefault((s.variant, s.trajectory, s.scene, s.zone), []).append(r)
    return cells


def paired_rows(results: Sequence[TrialResult]) -> list[dict[str, Any]]:
    """``paired`` of the JSON: every comparison in every (variant, trajectory, scene, zone) cell."""
    rows = []
    for (variant, trajectory, scene, zone), trials in _cells(results).items():
        for a, b in comparisons(present(trials)):
            n, dm, dm_se = paired(trials, a, b, max_disp)
            _, ds, ds_se = paired(trials, a, b, slips)
            rows.append({"a": a, "b": b, "variant": variant, "trajectory": trajectory, "scene": scene,
                         "zone": zone, "n": n, "max_disp_diff": dm, "max_disp_diff_se": dm_se,
                         "slip_diff": ds, "slip_diff_se": ds_se})
    return rows


def gamma_rows(results: Sequence[TrialResult], gammas: Sequence[float]) -> list[dict[str, Any]]:
    """``gamma`` of the JSON: mean slips ± se per controller and cell at each gamma, and the
    paired comparisons' slip differences at each gamma."""
    rows = []
    for gamma in gammas:
        metric = slips_at(gamma)
        for (variant, trajectory, scene, zone), trials in _cells(results).items():
            where = {"gamma": gamma, "variant": variant, "trajectory": trajectory, "scene": scene,
                     "zone": zone}
            for c in present(trials):
                values = [metric(r) for r in trials if r.spec.controller == c]
                rows.append({**where, "controller": c, "slip_mean": float(np.mean(values)),
                             "slip_se": standard_error(values)})
            for a, b in comparisons(present(trials)):
                n, d, se = paired(trials, a, b, metric)
                rows.append({**where, "a": a, "b": b, "n": n, "slip_diff": d, "slip_diff_se": se})
    return rows


def ordering_holds(results: Sequence[TrialResult], law: str = "dfpc") -> bool | None:
    """``law`` (d-FPC, or PFC) below PD below open loop in mean max displacement and in mean
    slips; None when one of the three did not run."""
    means: dict[str, tuple[float, float]] = {}
    for c in (law, "pd", "open-loop"):
        trials = [r for r in results if r.spec.controller == c]
        if not trials:
            return None
        means[c] = (float(np.mean([max_disp(r) for r in trials])), float(np.mean([slips(r) for r in trials])))
    return all(means[law][i] < means["pd"][i] < means["open-loop"][i] for i in (0, 1))


def sweep_rows(results: Sequence[TrialResult], variants: Sequence[str]) -> list[dict[str, Any]]:
    """``sweep`` of the JSON: per variant, zones and cells pooled, each controller's mean ± se and
    the paired comparisons (paired over every scene of the variant)."""
    out = []
    for v in variants:
        trials = [r for r in results if r.spec.variant == v]
        controllers = present(trials)
        row: dict[str, Any] = {"variant": v, "ordering_holds": ordering_holds(trials),
                               "pfc_ordering_holds": ordering_holds(trials, "pfc"), "controllers": {}}
        for c in controllers:
            mine = [r for r in trials if r.spec.controller == c]
            row["controllers"][c] = {
                "trials": len(mine), "max_disp_mean": float(np.mean([max_disp(r) for r in mine])),
                "max_disp_se": standard_error([max_disp(r) for r in mine]),
                "slip_mean": float(np.mean([slips(r) for r in mine])),
                "slip_se": standard_error([slips(r) for r in mine])}
        row["paired"] = []
        for a, b in comparisons(controllers):
            n, dm, dm_se = paired(trials, a, b, max_disp)
            _, ds, ds_se = paired(trials, a, b, slips)
            row["paired"].append({"a": a, "b": b, "n": n, "max_disp_diff": dm, "max_disp_diff_se": dm_se,
                                  "slip_diff": ds, "slip_diff_se": ds_se})
        out.append(row)
    return out
