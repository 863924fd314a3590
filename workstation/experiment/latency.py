"""The compute latency the lockstep sim applies: measured on this machine at start, or fixed.

In the lockstep sim a command takes effect ``latency`` of sim time after its frame's exposure
(workstation/experiment/runner.py). ``experiment --latency`` says where that figure comes from:

- ``measured`` (the default): before the trials, a short bench of each controller's own control
  step on this machine: :class:`workstation.control.stack.ControlStep` (JPEG decode, model image,
  contact, CLM, the s_hat predictor, the law) over a rendered stream of free then pressed frames
  (``workstation.bench.synthetic_jpeg_stream``), the median of the steps in contact after a
  warm-up. The rows that run the folder's predictor (d-FPC and its ablations, and the oracle rows,
  so that they differ from d-FPC's by the forward model alone) take d-FPC's figure; the thesis's
  chain is measured on its own (TFM rollout + CLM), PD on its own (the CLM), PFC and its
  ablations on PFC's (the CLM and the plan on the turn model), open loop is 0.
- ``fixed:MS`` (every closed-loop row) or ``fixed:pd=1,dfpc=18.5`` (per row or per group:
  ``pd``, ``dfpc``, ``dfpc-tfm``; each row takes its own name, else its group's): figures given,
  for runs that must give the same bytes on any machine.
- ``file:PATH``: the figures a previous run applied (the ``latency`` object of its JSON).
- ``config``: the ``[experiment] *_latency_ms`` figures (or ``--bench-json``'s), as before.
"""

from __future__ import annotations

import json
import os
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from protocol.settings import ConfigError
from workstation.control.loop import ControlLoop
from workstation.control.stack import ControlStack, ControlStep, thesis_chain
from workstation.experiment.config import ExperimentConfig

MODES = ("measured", "fixed", "file", "config")
FREE_FRAMES = 8  # no-contact frames first: the contact tracker's reference
WARM_UP_STEPS = 5  # steps in contact not timed (the first contact builds graphs, fills caches)
TIMED_STEPS = 30  # steps in contact timed per controller


def measure_group(controller: str) -> str:
    """Which measured step a row takes: none (open loop), pd, dfpc-tfm, pfc (its ablations too),
    else dfpc."""
    if controller in ("open-loop", "pd", "dfpc-tfm"):
        return controller
    return "pfc" if controller.startswith("pfc") else "dfpc"


@dataclass(frozen=True)
class LatencyPlan:
    """The latency (ms of sim time) every row of the run gets, and how it was obtained."""

    mode: str
    ms: dict[str, float]  # per row
    measured: dict[str, dict[str, float]] = field(default_factory=dict)  # per group: p50, mean, n
    cpu: str = ""
    load: float = -1.0  # 1-minute load average when measured (-1: not measured)

    def note(self) -> str:
        """For the tables: what the Comp. time column's first figure is."""
        if self.mode == "measured":
            parts = ", ".join(f"{g} {m['p50']:.2f} ms (median of {int(m['n'])} steps)"
                              for g, m in self.measured.items())
            return (f"Comp. time: the latency applied in sim time, MEASURED at the start of this run on "
                    f"{self.cpu}, load average {self.load:.1f}: {parts}")
        return f"Comp. time: the latency applied in sim time, {self.mode} (--latency), not measured"

    def to_json(self) -> dict[str, Any]:
        return {"mode": self.mode, "ms": dict(self.ms), "measured": self.measured, "cpu": self.cpu,
                "load": self.load}


def parse_latency(text: str) -> tuple[str, str]:
    """``--latency`` -> (mode, argument); ConfigError naming the forms on anything else."""
    mode, _, arg = text.partition(":")
    if mode not in MODES or (mode in ("fixed", "file")) != bool(arg):
        raise ConfigError(f"--latency: expected measured, config, fixed:MS, fixed:ROW=MS,... or file:PATH, "
                          f"got {text!r}")
    return mode, arg


def _ms(text: str, where: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0.0 <= value < 500.0:
        raise ConfigError(f"{where}: a latency is a number of ms in [0, 500), got {text!r}")
    return value


def fixed_plan(arg: str, controllers: Sequence[str]) -> LatencyPlan:
    """``fixed:MS`` or ``fixed:ROW=MS,GROUP=MS,...``."""
    if "=" not in arg:
        figure = _ms(arg, "--latency fixed")
        return LatencyPlan("fixed", {c: 0.0 if c == "open-loop" else figure for c in controllers})
    given: dict[str, float] = {}
    for item in arg.split(","):
        key, _, value = item.partition("=")
        given[key.strip()] = _ms(value.strip(), f"--latency fixed ({key.strip()})")
    ms = {}
    for c in controllers:
        for key in (c, measure_group(c)):
            if key in given:
                ms[c] = given[key]
                break
        else:
            if c != "open-loop":
                raise ConfigError(f"--latency fixed: no figure for {c} "
                                  f"(give {c}=MS or {measure_group(c)}=MS)")
            ms[c] = 0.0
    return LatencyPlan("fixed", ms)


def file_plan(path: Path, controllers: Sequence[str]) -> LatencyPlan:
    """The figures a previous run applied (its JSON's ``latency.ms``)."""
    try:
        data = json.loads(path.read_text())
        given = {str(k): float(v) for k, v in data["latency"]["ms"].items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ConfigError(f"--latency file:{path}: not an experiment JSON with latency.ms: {exc}") from None
    missing = [c for c in controllers if c not in given]
    if missing:
        raise ConfigError(f"--latency file:{path}: no figure for {', '.join(missing)}")
    return LatencyPlan("file", {c: given[c] for c in controllers})


def config_plan(cfg: ExperimentConfig, controllers: Sequence[str]) -> LatencyPlan:
    return LatencyPlan("config", {c: cfg.latency_ms(c) for c in controllers})


def time_control_step(loop: ControlLoop, stream: Sequence[bytes],
                      warm_up: int = WARM_UP_STEPS) -> list[float]:
    """Wall-clock ms of each step in contact after ``warm_up`` of them, decode included, as the
    lockstep runner times its own steps."""
    import numpy as np

    from protocol import decode_as
    from protocol.messages import TactileFrame

    control = ControlStep(loop, "panda0")
    pose = np.zeros(6)  # held still: the planned poses are the current one (no push in the state)
    samples: list[float] = []
    in_contact = 0
    for data in stream:
        t0 = time.perf_counter()
        frame = decode_as(TactileFrame, data)
        answer = control(frame, capture_ns=frame.capture_wall_ns, now_ns=frame.capture_wall_ns, seq=frame.seq,
                         stamp=frame.capture_wall_ns, pose6=pose)
        ms = (time.perf_counter() - t0) * 1e3
        if answer.result.in_contact:
            in_contact += 1
            if in_contact > warm_up:
                samples.append(ms)
    return samples


def measured_plan(stack: ControlStack, controllers: Sequence[str], steps: int = TIMED_STEPS,
                  log: Callable[[str], None] | None = None) -> LatencyPlan:
    """Bench each needed group's control step once (the module docstring) and give every row its
    group's median."""
    from workstation.bench import cpu_description, synthetic_jpeg_stream

    groups = sorted({measure_group(c) for c in controllers} - {"open-loop"})
    stream = synthetic_jpeg_stream(FREE_FRAMES, WARM_UP_STEPS + steps + 4, seed=0) if groups else []
    measured: dict[str, dict[str, float]] = {}
    for group in groups:
        bench = thesis_chain(stack) if group == "dfpc-tfm" else stack
        kind = group if group in ("pd", "pfc") else "dfpc"
        bench = replace(bench, controller=replace(bench.controller, kind=kind))
        if bench.models is not None:
            bench.models.predictor.warm_up(bench.graphs())  # export and compile before timing
        samples = time_control_step(bench.loop(), stream)
        if len(samples) < min(steps, 5):
            raise ConfigError(f"--latency measured: the bench stream gave {group} only {len(samples)} steps "
                              f"in contact under this [contact] config; give --latency fixed:MS")
        measured[group] = {"p50": round(statistics.median(samples), 3),
                           "mean": round(statistics.fmean(samples), 3), "n": len(samples)}
        if log is not None:
            log(f"latency: {group} control step {measured[group]['p50']:.2f} ms median of {len(samples)}")
    ms = {c: 0.0 if c == "open-loop" else measured[measure_group(c)]["p50"] for c in controllers}
    load = os.getloadavg()[0]
    cores = len(os.sched_getaffinity(0))
    if log is not None and load > cores:
        # Other work on the cores stretches every step: the figure is this moment's, not the machine's.
        log(f"latency: WARNING the load average ({load:.1f}) exceeds the {cores} cores this process may "
            f"use: the measured latencies include waiting for them; measure on a quiet machine or give "
            f"--latency fixed")
    return LatencyPlan("measured", ms, measured, cpu_description(), round(load, 2))


def latency_plan(spec: str, cfg: ExperimentConfig, stack: ControlStack, controllers: Sequence[str],
                 log: Callable[[str], None] | None = None) -> LatencyPlan:
    """The plan ``--latency spec`` asks for (``experiment`` and ``studies/gain_sweep.py`` share it,
    so gains are tuned under the latency the tables are run with)."""
    mode, arg = parse_latency(spec)
    if mode == "fixed":
        return fixed_plan(arg, controllers)
    if mode == "file":
        return file_plan(Path(arg), controllers)
    if mode == "config":
        return config_plan(cfg, controllers)
    return measured_plan(stack, controllers, log=log)
