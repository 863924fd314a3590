"""A whole closed-loop comparison: plan the trials from the seed, run them, record them."""

from __future__ import annotations

import logging
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from workstation.control.stack import ControlStack
from workstation.experiment.config import ExperimentConfig
from workstation.experiment.plant import Plant
from workstation.experiment.results import TrialResult, TrialSpec
from workstation.experiment.runner import run_trial

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Selection:
    """What ``experiment`` was asked to run."""

    controllers: tuple[str, ...]
    trajectories: tuple[str, ...]
    scenes: tuple[str, ...]
    zones: tuple[int, ...]
    repeats: int


# Every table with its ablation, thesis-chain, oracle and PFC rows, 20 scenes a cell (issue 19).
FULL = Selection(("open-loop", "pd", "dfpc", "pd-rate", "dfpc-rate", "dfpc-pred", "dfpc-tfm", "dfpc-oracle",
                  "pfc", "pfc-fixed-gain", "pfc-no-drift"),
                 ("linear", "circular"), ("single", "cluster"), (1, 2, 3), 20)
# The headline: Table 6.1's single stem, linear push, every row, 20 scenes a zone.
HEADLINE = Selection(FULL.controllers, ("linear",), ("single",), (1, 2, 3), 20)
# Under five minutes on a 2-core CPU, and still Table 6.1's single-stem linear push for the
# three controllers in the three zones (two repeats, so the table has a spread).
QUICK = Selection(("open-loop", "pd", "dfpc"), ("linear",), ("single",), (1, 2, 3), 2)


class RerunTrials:
    """Every trial into one Rerun recording: ``trials/<traj>/<scene>/z<zone>/r<repeat>/<controller>/*``
    on the ``push_time`` timeline (seconds since the push began)."""

    def __init__(self, path: Path, application_id: str = "tfm-experiment") -> None:
        import rerun as rr

        self._rr = rr
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream(application_id)
        self.rec.save(str(path))
        from workstation.viz.layouts import TrialsLayout

        self.layout = TrialsLayout(self.rec)  # per zone, the controllers overlaid (issue 20)

    def log_trial(self, r: TrialResult) -> None:
        rr = self._rr
        s = r.spec
        # Entity path parts keep to letters, digits, "-", "_", ".": sim.friction=0.3 -> sim.friction_0.3.
        variant = re.sub(r"[^A-Za-z0-9_.-]", "_", s.variant) + "/" if s.variant else ""
        base = f"trials/{variant}{s.trajectory}/{s.scene}/z{s.zone}/r{s.repeat}/{s.controller}"
        if not r.t_s:
            return
        self.layout.seen(base, s.trajectory, s.scene, s.zone, s.controller, s.repeat)
        times = rr.TimeColumn("push_time", duration=np.asarray(r.t_s, float))

        def col(values: Sequence[float | None]) -> Any:
            return rr.Scalars.columns(scalars=np.array([np.nan if v is None else v for v in values], float))

        self.rec.send_columns(f"{base}/s_true", indexes=[times], columns=col(r.s_true))
        self.rec.send_columns(f"{base}/s_est", indexes=[times], columns=col(r.s_est))
        self.rec.send_columns(f"{base}/action_rad_s", indexes=[times], columns=col(r.action_rad_s))
        m = r.metrics
        self.rec.log(f"{base}/metrics", rr.TextDocument(
            f"max_disp {m.max_disp:.4f}  slips {m.slips}  disp_integral {m.disp_integral:.4f}  "
            f"action_integral {m.action_integral:.4f}  lost_contact {m.lost_contact}  "
            f"latency {r.latency_ms:.2f} ms  scene seed {s.scene_seed} direction {s.direction:+d}"),
            static=True)

    def log_tables(self, markdown: str) -> None:
        self.rec.log("tables", self._rr.TextDocument(markdown, media_type="text/markdown"), static=True)

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()


def run_trials(specs: Sequence[TrialSpec], cfg: ExperimentConfig, stack: ControlStack | None,
               progress: bool = True, recording: RerunTrials | None = None,
               latency_ms: Mapping[str, float] | None = None,
               plants: Mapping[str, Plant] | None = None) -> list[TrialResult]:
    """Every trial in order, with a progress bar; results in the same order as ``specs``. Each
    row's latency is ``latency_ms[controller]`` (the configured one when None), each trial's plant
    ``plants[spec.variant]`` (the defaults when None)."""
    from tqdm import tqdm

    results: list[TrialResult] = []
    bar = tqdm(specs, desc="trials", unit="trial", disable=not progress, dynamic_ncols=True)
    try:
        for spec in bar:
            bar.set_postfix_str(spec.label())
            latency = None if latency_ms is None else latency_ms[spec.controller]
            plant = None if plants is None else plants[spec.variant]
            r = run_trial(spec, cfg, stack, latency_ms=latency, plant=plant)
            results.append(r)
            if recording is not None:
                recording.log_trial(r)
    except KeyboardInterrupt:
        raise TrialsInterrupted(results, len(specs)) from None
    finally:
        bar.close()
    return results


class TrialsInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`run_trials`, carrying the trials that finished (the caller keeps them)."""

    def __init__(self, results: list[TrialResult], planned: int) -> None:
        super().__init__(f"interrupted after {len(results)} of {planned} trials")
        self.results, self.planned = results, planned
