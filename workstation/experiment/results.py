"""Trials, their results, and the per-cell rows of ``experiment --json`` (docs/protocol.md)."""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from workstation.experiment.metrics import TrialMetrics, standard_error, summarise

# Every row the experiment can run, in table order (docs/experiments.md, "Rows"): the three
# controllers of the thesis, d-FPC's ablations (workstation/control/controllers.py), the thesis's
# chain (TFM -> CLM -> d-FPC, whatever the folder's d-FPC reads by default), the oracle rows
# (the law on the sim's own future in place of the learned forward model), and PFC on the
# folder's turn model with its ablations (workstation/control/pfc.py).
ABLATION_ROWS = ("pd-rate", "dfpc-rate", "dfpc-pred")
ORACLE_ROWS = ("dfpc-oracle", "pd-rate-oracle", "dfpc-rate-oracle", "dfpc-pred-oracle")
# PFC on the folder's turn model and its ablations (workstation/control/pfc.py)
PFC_ROWS = ("pfc", "pfc-fixed-gain", "pfc-no-drift")
CONTROLLERS = ("open-loop", "pd", "dfpc", *ABLATION_ROWS, "dfpc-tfm", *ORACLE_ROWS, *PFC_ROWS)
THESIS_CHAIN = "dfpc-tfm"


@dataclass(frozen=True)
class Law:
    """What a row runs: the control law's kind, and where its s_hat comes from."""

    kind: str  # workstation.control.config CONTROLLERS
    oracle: bool = False  # s_hat from the sim rolled forward (workstation/experiment/oracle.py)
    chain: bool = False  # s_hat from the TFM's frames read by the CLM, time derivative


def row_law(controller: str) -> Law:
    """The law behind an experiment row name (ValueError for a name that is not a row)."""
    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}; rows are {', '.join(CONTROLLERS)}")
    if controller == THESIS_CHAIN:
        return Law("dfpc", chain=True)
    if controller.endswith("-oracle"):
        return Law(controller.removesuffix("-oracle"), oracle=True)
    return Law(controller)
TRAJECTORIES = ("linear", "circular")
SCENES = ("single", "cluster")
ZONES = (1, 2, 3)

# The contract's field order (docs/protocol.md, "experiment").
ROW_FIELDS = ("controller", "trajectory", "scene", "zone", "trials", "max_disp_mean", "max_disp_std",
              "slip_mean", "slip_std", "disp_integral_mean", "action_integral_mean", "comp_ms_mean",
              "lost_contact", "max_disp_se", "slip_se")


@dataclass(frozen=True)
class TrialSpec:
    """One push: which controller, on which scene; the scene is the same for every controller."""

    controller: str
    trajectory: str
    scene: str
    zone: int
    repeat: int
    scene_seed: int  # seeds the randomised scene (stiffness, position, berry mass)
    direction: int  # +1 / -1 along base Y
    variant: str = ""  # the plant variant of a robustness sweep ("sim.friction=0.3"); "" = the base plant

    @property
    def scene_key(self) -> tuple[str, str, str, int, int]:
        """Trials with one key share one scene and plant (and differ only in the controller)."""
        return (self.variant, self.trajectory, self.scene, self.zone, self.repeat)

    def label(self) -> str:
        return f"{self.controller}/{self.trajectory}/{self.scene}/z{self.zone}/r{self.repeat}"


def scene_seed(seed: int, trajectory: str, scene: str, zone: int, repeat: int) -> tuple[int, int]:
    """The scene seed and push direction of one cell and repeat, derived from the master seed."""
    ss = np.random.SeedSequence([seed, TRAJECTORIES.index(trajectory), SCENES.index(scene), zone, repeat])
    state = ss.generate_state(2)
    return int(state[0] & 0x7FFFFFFF), 1 if int(state[1]) % 2 == 0 else -1


def plan_trials(seed: int, controllers: Sequence[str], trajectories: Sequence[str],
                scenes: Sequence[str], zones: Sequence[int], repeats: int,
                variants: Sequence[str] = ("",)) -> list[TrialSpec]:
    """Every trial asked for, grouped by scene so that one scene's controllers run together; each
    plant variant meets the same scenes (a sweep is paired across its values too)."""
    specs = []
    for variant in variants:
        for trajectory in trajectories:
            for scene in scenes:
                for zone in zones:
                    for repeat in range(repeats):
                        sseed, direction = scene_seed(seed, trajectory, scene, zone, repeat)
                        specs += [TrialSpec(c, trajectory, scene, zone, repeat, sseed, direction, variant)
                                  for c in controllers]
    return specs


@dataclass
class TrialResult:
    """A finished trial: its metrics and the series a plot needs (one entry per control step)."""

    spec: TrialSpec
    metrics: TrialMetrics
    t_s: list[float]  # frame time since the push began (sim s)
    s_true: list[float | None]  # ground-truth stem location, None when not in contact
    action_rad_s: list[float]  # A_t the controller commanded
    s_est: list[float | None] = field(default_factory=list)  # the controller's own s_t
    latency_ms: float = 0.0  # modelled compute latency applied in sim time (deterministic)
    measured_ms: list[float] = field(default_factory=list)  # wall-clock compute per step (varies)


def _finite(x: float) -> float:
    return x if math.isfinite(x) else 0.0


def cell_rows(results: Iterable[TrialResult]) -> list[dict[str, Any]]:
    """One row per (controller, trajectory, scene, zone), in the contract's fields and order."""
    cells: dict[tuple[str, str, str, int], list[TrialResult]] = {}
    for r in results:
        s = r.spec
        cells.setdefault((s.controller, s.trajectory, s.scene, s.zone), []).append(r)

    def order(key: tuple[str, str, str, int]) -> tuple[int, int, int, int]:
        c, t, sc, z = key
        return (CONTROLLERS.index(c), TRAJECTORIES.index(t), SCENES.index(sc), z)

    rows = []
    for key in sorted(cells, key=order):
        trials = cells[key]
        ms = [t.metrics for t in trials]
        md = summarise([m.max_disp for m in ms])
        sl = summarise([float(m.slips) for m in ms])
        row = {
            "controller": key[0], "trajectory": key[1], "scene": key[2], "zone": key[3],
            "trials": len(trials),
            "max_disp_mean": md.mean, "max_disp_std": md.std,
            "slip_mean": sl.mean, "slip_std": sl.std,
            "disp_integral_mean": summarise([m.disp_integral for m in ms]).mean,
            "action_integral_mean": summarise([m.action_integral for m in ms]).mean,
            "comp_ms_mean": summarise([t.latency_ms for t in trials]).mean,
            "lost_contact": sum(1 for m in ms if m.lost_contact),
            "max_disp_se": standard_error([m.max_disp for m in ms]),
            "slip_se": standard_error([float(m.slips) for m in ms]),
        }
        rows.append({k: (_finite(v) if isinstance(v, float) else v) for k, v in row.items()})
    return rows


def experiment_json(seed: int, results: Iterable[TrialResult], **extra: Any) -> dict[str, Any]:
    """The ``experiment --json`` object: exactly the fields of docs/protocol.md (``extra``: the
    analysis sections ``experiment`` adds, each documented there)."""
    return {"seed": seed, "rows": cell_rows(r for r in results if not r.spec.variant), **extra}


def trials_to_json(results: Iterable[TrialResult]) -> list[dict[str, Any]]:
    """Finished trials as plain JSON data (spec, metrics and series), for redrawing figures
    without running the trials again; :func:`trials_from_json` reads them back."""
    return [json.loads(json.dumps(asdict(r), default=_plain)) for r in results]


def trials_from_json(rows: Sequence[dict[str, Any]]) -> list[TrialResult]:
    """The trials :func:`trials_to_json` wrote."""
    return [TrialResult(**{**row, "spec": TrialSpec(**row["spec"]),
                           "metrics": TrialMetrics(**row["metrics"])}) for row in rows]


def _plain(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"{type(obj).__name__} is not JSON data")


def write_json(path: Path, obj: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    # Rounded so that the last bits of float summation order never show as a diff.
    path.write_text(json.dumps(_rounded(obj), indent=2) + "\n")


def _rounded(obj: Any) -> Any:
    if isinstance(obj, float):
        return round(obj, 9) if math.isfinite(obj) else None  # JSON has no NaN
    if isinstance(obj, dict):
        return {k: _rounded(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_rounded(v) for v in obj]
    return obj


def timings_json(results: Iterable[TrialResult]) -> dict[str, Any]:
    """Measured wall-clock compute per control step, per controller (p50/p99): varies run to run."""
    per: dict[str, list[float]] = {}
    for r in results:
        per.setdefault(r.spec.controller, []).extend(r.measured_ms)
    out: dict[str, Any] = {}
    for c in sorted(per, key=CONTROLLERS.index):
        a = np.asarray(per[c], dtype=np.float64)
        out[c] = ({"steps": int(a.size), "p50": float(np.percentile(a, 50)),
                   "p99": float(np.percentile(a, 99)), "mean": float(a.mean())} if a.size else {"steps": 0})
    return {"measured_compute_ms": out}
