"""One lockstep trial, in-process: the sim, the bridge's motion generator, the edge agent's
encoder and the very control loop ``tfm-workstation run`` uses, with no Zenoh in between.

It is the sim's lockstep clock: the world advances only once the controller has
answered each frame, and the answer takes effect ``latency_ms`` of *sim* time after
the frame's exposure (the bridge applies a YawCommand at its own stamp, and the
command is stamped capture + latency). The latency is one figure per controller for the
whole run (``experiment`` measures it at start, workstation/experiment/latency.py, or takes
a fixed figure), not each step's wall-clock compute time, so one run's trials are
deterministic given it; the measured compute time of every step is kept beside it
(``TrialResult.measured_ms``) and reported apart.

Each 1 ms period is the bridge's own (:class:`workstation.sim.lockstep.LockstepCore`,
the same core the bridge process wraps with Zenoh): the push starts after ``settle_s``
at rest; when a frame is due (from push time 0, every 1/60 s) it is encoded as
``finger-edge`` does (JPEG through ``FrameEncoder``), put through the wire codec and
answered by the control stack's :class:`workstation.control.stack.ControlStep` (the model
image, ``ControlLoop.step``, the YawCommand), whose command goes to the bridge's own
watchdog; then the world steps.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from protocol import decode_as
from protocol.messages import PushSpec, TactileFrame, YawCommand
from workstation.bridge.limits import Limits
from workstation.bridge.motion import MotionGenerator
from workstation.bridge.watchdog import CommandWatchdog
from workstation.control.loop import ControlLoop, Event, StepResult
from workstation.control.stack import ControlStack, ControlStep, build_stack, thesis_chain
from workstation.experiment.config import ExperimentConfig
from workstation.experiment.metrics import trial_metrics
from workstation.experiment.oracle import OracleForwardModel
from workstation.experiment.plant import Plant, model_plant
from workstation.experiment.results import TrialResult, TrialSpec, row_law
from workstation.geometry import pose6
from workstation.sim.lockstep import CameraImage, LockstepCore, Tick

log = logging.getLogger(__name__)

# The lockstep sim's clock origin: fixed, so every stamp (and hence every result) is reproducible.
EPOCH_WALL_NS = 1_700_000_000_000_000_000


def make_push(cfg: ExperimentConfig, spec: TrialSpec) -> PushSpec:
    if spec.trajectory == "linear":
        return PushSpec("linear", cfg.linear_distance_m, cfg.linear_duration_s, spec.direction)
    roll_sign = 1.0 if (spec.scene_seed >> 3) % 2 == 0 else -1.0
    return PushSpec("circular", cfg.circular_distance_m, cfg.circular_duration_s, spec.direction,
                    rise_m=cfg.circular_rise_m, roll_rad=roll_sign * cfg.circular_roll_rad)


@dataclass
class StepLog:
    """Everything about one control step that the Rerun recording shows."""

    t_s: float
    s_true: float | None
    s_est: float | None
    s_ref: float | None
    s_hat: tuple[float, ...]
    action_rad_s: float
    normal_force_n: float
    events: tuple[Event, ...] = field(default_factory=tuple)


TrialObserver = Callable[[TrialSpec, StepLog], None]
#: Called after every control step of the push with the live world, the motion generator and
#: the sim clock (ns); for diagnostics that roll the world forward and restore it
#: (studies/action_effect.py). Whatever it does to the world it must undo.
FrameHook = Callable[[Any, MotionGenerator, int], None]
#: Called once with the trial's freshly built loop, the live world and the motion generator,
#: before the push; for studies whose law needs the world itself (studies/pfc_trials.py swaps
#: the loop's controller for one that rolls the world forward under candidate yaw rates).
LoopHook = Callable[[ControlLoop, Any, MotionGenerator], None]


def run_trial(spec: TrialSpec, cfg: ExperimentConfig, stack: ControlStack | None = None,
              observer: TrialObserver | None = None,
              frame_hook: FrameHook | None = None, *, latency_ms: float | None = None,
              plant: Plant | None = None, loop_hook: LoopHook | None = None) -> TrialResult:
    """Run one push to the end in the lockstep sim and score it, with ``stack``'s controller
    (workstation/control/stack.py; the defaults and no models when None), on ``plant`` (when
    None: the scene and renderer defaults, rendering what the stack's model was trained on), its
    command taking effect ``latency_ms`` of sim time after the frame (the configured figure,
    ``cfg.latency_ms``, when None)."""
    from workstation.bridge.sim_backend import SimBackend
    from workstation.sim.world import SimWorld

    stack = stack or build_stack(None)
    # a study that gives no plant must still show a model the frames it knows (the shipped
    # default renderer is the shipped model's, not necessarily this one's)
    plant = plant or model_plant(Plant(), stack.models)
    world = SimWorld(plant.scene_config(spec.scene, spec.zone, spec.direction, spec.scene_seed),
                     timestep_s=cfg.timestep_s, renderer=plant.renderer_config())
    limits = Limits()
    watchdog = CommandWatchdog(cfg.robot_id, limits.yaw_rate_rad_s, limits.absurd_yaw_rate_rad_s)
    motion = MotionGenerator(limits, watchdog, cfg.timestep_s)
    loop = _trial_loop(spec, cfg, stack, world, motion)
    if loop_hook is not None:
        loop_hook(loop, world, motion)
    control = ControlStep(loop, cfg.robot_id)
    backend = SimBackend(timestep_s=cfg.timestep_s, world=world)
    backend.connect()
    core = LockstepCore(backend, motion, robot_id=cfg.robot_id, period_ns=round(cfg.timestep_s * 1e9),
                        camera_rate_hz=cfg.frame_rate_hz, epoch_wall_ns=EPOCH_WALL_NS,
                        epoch_mono_ns=EPOCH_WALL_NS)
    push = make_push(cfg, spec)
    settle_steps = round(cfg.settle_s / cfg.timestep_s)
    if latency_ms is None:
        latency_ms = cfg.latency_ms(spec.controller)
    trial = _TrialFrames(spec, cfg, control, round(latency_ms * 1e6), settle_steps * core.period_ns, observer)

    def hook(tick: Tick) -> None:
        # After the frame's command is in the watchdog, as the probe's roll-outs expect.
        if frame_hook is not None and tick.frame is not None and tick.out.phase == "pushing":
            frame_hook(world, motion, tick.stamp_wall_ns)

    max_steps = settle_steps + round((push.duration_s + 2.0) / cfg.timestep_s)
    outcome = core.run_push(push, 1, settle_steps=settle_steps, max_steps=max_steps,
                            controller=trial.answer, on_tick=hook if frame_hook is not None else None)
    if outcome != "done":
        log.warning("%s: the push did not finish within %d steps", spec.label(), max_steps)
    metrics = trial_metrics(trial.t_s, trial.s_true, trial.actions)
    return TrialResult(spec=spec, metrics=metrics, t_s=trial.t_s, s_true=trial.s_true,
                       action_rad_s=trial.actions, s_est=trial.s_est, latency_ms=latency_ms,
                       measured_ms=trial.measured)


class _TrialFrames:
    """The per-frame controller of one trial: each frame through the edge agent's encoder and
    the wire codec to the stack's :class:`ControlStep`, and the push's trace kept for scoring.

    The command is stamped ``latency_ns`` after the frame's capture, so the bridge's watchdog
    applies it that much later on the sim clock (the module docstring)."""

    def __init__(self, spec: TrialSpec, cfg: ExperimentConfig, control: ControlStep, latency_ns: int,
                 push_start_ns: int, observer: TrialObserver | None) -> None:
        from finger_edge.config import AgentConfig
        from finger_edge.pipeline import FrameEncoder

        self.spec, self.cfg, self.control, self.latency_ns = spec, cfg, control, latency_ns
        self.encoder = FrameEncoder(AgentConfig(jpeg_quality=cfg.jpeg_quality))
        self.push_start_ns = push_start_ns
        self.observer = observer
        self.t_s: list[float] = []
        self.s_true: list[float | None] = []
        self.actions: list[float] = []
        self.s_est: list[float | None] = []
        self.measured: list[float] = []

    def _wire(self, image: CameraImage) -> bytes:
        """The frame as ``finger-edge`` publishes it (JPEG, capture stamps = the sim stamps)."""
        payload, w, h = self.encoder.encode(image.image)
        return TactileFrame(finger_id=self.cfg.finger_id, seq=image.seq, capture_mono_ns=image.sim_ns,
                            capture_wall_ns=image.stamp_wall_ns, publish_wall_ns=image.stamp_wall_ns,
                            encoding=self.encoder.encoding, width=w, height=h, data=payload).encode()

    def answer(self, tick: Tick) -> YawCommand:
        assert tick.frame is not None
        wire = self._wire(tick.frame)
        t0 = time.perf_counter()
        frame = decode_as(TactileFrame, wire)
        answer = self.control(frame, capture_ns=frame.capture_wall_ns, now_ns=tick.stamp_wall_ns,
                              seq=frame.seq, stamp=tick.stamp_wall_ns + self.latency_ns,
                              pose6=pose6(tick.position_m, tick.orientation_xyzw),
                              orientation_xyzw=tick.orientation_xyzw, state=tick.state)
        cmd, result = answer.command, answer.result
        measured_ms = (time.perf_counter() - t0) * 1e3
        if tick.out.phase == "pushing":
            self._keep(tick, result, measured_ms)
        return cmd

    def _keep(self, tick: Tick, result: StepResult, measured_ms: float) -> None:
        assert tick.frame is not None
        truth = tick.frame.truth
        t = (tick.sim_ns - self.push_start_ns) / 1e9
        s = float(truth.s) if truth.in_contact and truth.s is not None else None
        self.t_s.append(t)
        self.s_true.append(s)
        self.actions.append(float(result.yaw_rate_rad_s))
        self.s_est.append(result.s_t)
        self.measured.append(measured_ms)
        if self.observer is not None:
            self.observer(self.spec, StepLog(t, s, result.s_t, result.s_ref, result.s_hat,
                                             float(result.yaw_rate_rad_s), float(truth.normal_force_n),
                                             result.events))


def _trial_loop(spec: TrialSpec, cfg: ExperimentConfig, stack: ControlStack, world: Any,
                motion: MotionGenerator) -> ControlLoop:
    """The stack's loop for the row ``spec.controller`` (results.row_law): the thesis's chain
    swaps in the TFM's s_hat, the oracle rows the sim's own, ``s_t_source = "truth"`` the sim's
    s_t."""
    law = row_law(spec.controller)
    locator = TruthLocator(world) if cfg.s_t_source == "truth" else None
    if law.chain:
        stack = thesis_chain(stack)
    if not law.oracle:
        return stack.loop(law.kind, locator=locator)
    horizon = stack.loop_config.horizon
    oracle = OracleForwardModel(world, motion, cfg.oracle_horizon or horizon, cfg.frame_rate_hz,
                                stack.locator if locator is None else locator, cfg.robot_id)
    return stack.loop(law.kind, s_hat=oracle, locator=locator)


class TruthLocator:
    """A "CLM" that reads the sim's ground truth for the current frame (diagnostic only).

    It answers for the world's present instant whatever frames it is given, so it is only
    valid for s_t (one current frame), which is where the runner uses it; out of contact it
    holds the last location seen.
    """

    def __init__(self, world: Any) -> None:
        self.world = world
        self.last = 0.5

    def locate(self, frames: Any, reference: Any) -> np.ndarray:
        truth = self.world.truth()
        if truth.in_contact and truth.s is not None:
            self.last = float(truth.s)
        return np.full(len(frames), self.last)
