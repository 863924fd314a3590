"""One lockstep trial, in-process: the sim, the bridge's motion generator, the edge agent's
encoder and the very control loop ``tfm-workstation run`` uses, with no Zenoh in between.

It is the sim's lockstep clock: the world advances only once the controller has
answered each frame, and the answer takes effect ``latency_ms`` of *sim* time after
the frame's exposure (the bridge applies a YawCommand at its own stamp, and the
command is stamped capture + latency). The latency is a fixed, configured figure
per controller (``ExperimentConfig``), not the wall-clock compute time of this run,
so the same seed gives the same numbers on any machine; the measured compute time
of every step is kept beside it (``TrialResult.measured_ms``) and reported apart.

Per 1 ms step, in the bridge's order (workstation/bridge/process.py): start the
push after ``settle_s`` at rest, the motion generator's limited twist, the
RobotState; when a frame is due (from push time 0, every 1/60 s), render, encode
as ``finger-edge`` does (JPEG through ``FrameEncoder``), put it through the wire
codec, turn it into the model image and hand it to ``ControlLoop.step``; submit the
YawCommand to the bridge's own watchdog; step the world.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocol import decode_as
from protocol.images import frame_image
from protocol.messages import PushSpec, RobotState, TactileFrame, YawCommand
from workstation.bridge.limits import Limits
from workstation.bridge.motion import MotionGenerator, MotionOutput
from workstation.bridge.watchdog import CommandWatchdog
from workstation.control.config import ContactConfig, ControllerConfig, resolve_prediction
from workstation.control.loop import (
    ControlLoop,
    FrameInput,
    Locator,
    PredictionRequest,
    SHatPrediction,
    SHatPredictor,
    current_location,
)
from workstation.experiment.config import ExperimentConfig
from workstation.experiment.metrics import trial_metrics
from workstation.experiment.oracle import OracleForwardModel
from workstation.experiment.results import TrialResult, TrialSpec
from workstation.geometry import pose6, quat_to_euler_zyx
from workstation.models.preprocess import to_model_image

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
class Models:
    """What the controllers need from the model folder, loaded once for every trial."""

    locator: Locator | None  # the CLM (PD, d-FPC and the oracle's s_t)
    s_hat: SHatPredictor | None  # TFM + CLM (d-FPC)
    horizon: int
    context: int
    backend: str = ""
    precision: str = ""
    s_hat_drift: SHatPredictor | None = None  # s_t + the drift head (d-FPC), when the folder has one


def load_models(model_dir: Path | None, backend: str = "auto", threads: int | None = None) -> Models:
    """The model folder (the shipped default when None), loaded as ``tfm-workstation run`` loads it."""
    from workstation.control.loop import ModelSHat
    from workstation.live.models import DEFAULT_MODEL_DIR
    from workstation.live.models import load_models as live_load_models

    bundle, predictor = live_load_models(model_dir or DEFAULT_MODEL_DIR, backend=backend, threads=threads)
    return Models(locator=predictor, s_hat=ModelSHat(predictor, bundle.scaler),
                  horizon=bundle.tfm_config.horizon, context=bundle.tfm_config.context,
                  backend=str(getattr(predictor, "backend", backend)),
                  precision=str(getattr(predictor, "precision", "")),
                  s_hat_drift=ModelSHat(predictor, bundle.scaler, bundle.drift)
                  if bundle.drift is not None else None)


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
    events: tuple[str, ...] = field(default_factory=tuple)


TrialObserver = Callable[[TrialSpec, StepLog], None]
#: Called after every control step of the push with the live world, the motion generator and
#: the sim clock (ns); for diagnostics that roll the world forward and restore it
#: (benchmarks/action_effect.py). Whatever it does to the world it must undo.
FrameHook = Callable[[Any, MotionGenerator, int], None]


def run_trial(spec: TrialSpec, cfg: ExperimentConfig, models: Models | None,
              controller_config: ControllerConfig | None = None,
              contact_config: ContactConfig | None = None,
              observer: TrialObserver | None = None,
              frame_hook: FrameHook | None = None) -> TrialResult:
    """Run one push to the end in the lockstep sim and score it."""
    from finger_edge.config import AgentConfig
    from finger_edge.pipeline import FrameEncoder
    from workstation.sim.scene import SceneConfig
    from workstation.sim.world import SimWorld

    kind = "dfpc" if spec.controller == "dfpc-oracle" else spec.controller
    ctrl_cfg = controller_config or ControllerConfig()
    from dataclasses import replace

    ctrl_cfg = replace(ctrl_cfg, kind=kind)
    if kind == "dfpc":
        # The oracle takes the derivative the learned d-FPC takes with this model folder.
        ctrl_cfg = resolve_prediction(ctrl_cfg, models is not None and models.s_hat_drift is not None)
    world = SimWorld(SceneConfig(scene=spec.scene, zone=spec.zone, direction=spec.direction,
                                 seed=spec.scene_seed), timestep_s=cfg.timestep_s)
    limits = Limits()
    watchdog = CommandWatchdog(cfg.robot_id, limits.yaw_rate_rad_s, limits.absurd_yaw_rate_rad_s)
    motion = MotionGenerator(limits, watchdog, cfg.timestep_s)
    push = make_push(cfg, spec)

    locator = models.locator if models is not None else None
    if cfg.s_t_source == "truth":
        locator = TruthLocator(world)
    s_hat: SHatPredictor | None = None
    horizon = models.horizon if models is not None else 10
    if spec.controller == "dfpc":
        if models is None or models.s_hat is None:
            raise ValueError("d-FPC needs a model folder (TFM + CLM)")
        s_hat = models.s_hat_drift if ctrl_cfg.dfpc_s_hat == "drift" else models.s_hat
        if cfg.dfpc_anchor == "current" and locator is not None and s_hat is not None:
            s_hat = AnchoredSHat(s_hat, locator)
    elif spec.controller == "dfpc-oracle":
        s_hat = OracleForwardModel(world, motion, cfg.oracle_horizon or horizon, cfg.frame_rate_hz,
                                   locator, cfg.robot_id)
    if spec.controller in ("pd", "dfpc", "dfpc-oracle") and locator is None:
        raise ValueError(f"{spec.controller} needs the CLM of a model folder for s_t")
    from workstation.control.loop import LoopConfig

    loop_cfg = LoopConfig(context=models.context if models is not None else 5, horizon=horizon)
    loop = ControlLoop(ctrl_cfg, contact_config or ContactConfig(), locator=locator,
                       s_hat_predictor=s_hat, loop_config=loop_cfg)
    encoder = FrameEncoder(AgentConfig(jpeg_quality=cfg.jpeg_quality))
    latency_ms = cfg.latency_ms(spec.controller)
    latency_ns = round(latency_ms * 1e6)

    period_ns = round(cfg.timestep_s * 1e9)
    frame_period_ns = 1e9 / cfg.frame_rate_hz
    settle_steps = round(cfg.settle_s / cfg.timestep_s)
    sim_ns, step, seq, frame_origin_ns, frame_index = 0, 0, 0, 0, 0
    push_start_ns: int | None = None
    t_s: list[float] = []
    s_true: list[float | None] = []
    actions: list[float] = []
    s_est: list[float | None] = []
    measured: list[float] = []
    max_steps = settle_steps + round((push.duration_s + 2.0) / cfg.timestep_s)
    while step < max_steps:
        now_ns = EPOCH_WALL_NS + sim_ns
        if step == settle_steps:
            watchdog.clear()
            motion.start_push(push, 1)
            push_start_ns, frame_origin_ns, frame_index = sim_ns, sim_ns, 0
        position, quat = world.finger_pose()
        out = motion.step(quat, now_ns)
        if sim_ns >= frame_origin_ns + frame_index * frame_period_ns:
            state = _robot_state(cfg.robot_id, seq, now_ns, sim_ns, position, quat, out, motion)
            image = world.render()
            truth = world.truth()
            payload, w, h = encoder.encode(image)
            wire = TactileFrame(finger_id=cfg.finger_id, seq=seq, capture_mono_ns=sim_ns,
                                capture_wall_ns=now_ns, publish_wall_ns=now_ns, encoding=encoder.encoding,
                                width=w, height=h, data=payload).encode()
            t0 = time.perf_counter()
            frame = decode_as(TactileFrame, wire)
            model_image = to_model_image(frame_image(frame))
            result = loop.step(FrameInput(seq=frame.seq, capture_ns=frame.capture_wall_ns, image=model_image,
                                          pose6=pose6(position, quat), orientation_xyzw=quat, state=state),
                               now_ns)
            cmd = YawCommand(robot_id=cfg.robot_id, seq=seq, stamp_wall_ns=now_ns + latency_ns,
                             yaw_rate_rad_s=result.yaw_rate_rad_s, pivot=result.pivot,
                             valid_for_ms=result.valid_for_ms, frame_seq=frame.seq,
                             frame_capture_wall_ns=frame.capture_wall_ns)
            measured_ms = (time.perf_counter() - t0) * 1e3
            watchdog.submit(cmd, now_ns)
            if push_start_ns is not None and out.phase == "pushing":
                t = (sim_ns - push_start_ns) / 1e9
                s = float(truth.s) if truth.in_contact and truth.s is not None else None
                t_s.append(t)
                s_true.append(s)
                actions.append(float(result.yaw_rate_rad_s))
                s_est.append(result.s_t)
                measured.append(measured_ms)
                if observer is not None:
                    observer(spec, StepLog(t, s, result.s_t, result.s_ref, result.s_hat,
                                           float(result.yaw_rate_rad_s), float(truth.normal_force_n),
                                           result.events))
                if frame_hook is not None:
                    frame_hook(world, motion, now_ns)
            seq += 1
            frame_index += 1
        world.step(out.linear_m_s, out.angular_rad_s)
        sim_ns += period_ns
        step += 1
        if push_start_ns is not None and out.phase == "done":
            break
    else:
        log.warning("%s: the push did not finish within %d steps", spec.label(), max_steps)
    metrics = trial_metrics(t_s, s_true, actions)
    return TrialResult(spec=spec, metrics=metrics, t_s=t_s, s_true=s_true, action_rad_s=actions,
                       s_est=s_est, latency_ms=latency_ms, measured_ms=measured)


class AnchoredSHat:
    """TFM + CLM predictions shifted so the first predicted step sits at the CLM's s_t."""

    def __init__(self, inner: SHatPredictor, locator: Locator) -> None:
        self.inner = inner
        self.locator = locator

    def __call__(self, request: PredictionRequest) -> SHatPrediction:
        out = self.inner(request)
        if isinstance(out, SHatPrediction):
            s_hat, frames = np.asarray(out.s_hat, float), out.frames
        else:
            s_hat, frames = np.asarray(out, float), None
        return SHatPrediction(current_location(request, self.locator) + (s_hat - s_hat[0]), frames)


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


def _robot_state(robot_id: str, seq: int, now_ns: int, sim_ns: int, position: np.ndarray,
                 quat: np.ndarray, out: MotionOutput, motion: MotionGenerator) -> RobotState:
    """The RobotState the bridge would publish this period (workstation/bridge/process.py)."""

    def t3(a: np.ndarray) -> tuple[float, float, float]:
        return (float(a[0]), float(a[1]), float(a[2]))

    return RobotState(
        robot_id=robot_id, seq=seq, stamp_wall_ns=now_ns, stamp_mono_ns=EPOCH_WALL_NS + sim_ns,
        position_m=t3(position), orientation_xyzw=(float(quat[0]), float(quat[1]), float(quat[2]),
                                                   float(quat[3])),
        euler_zyx_rad=t3(quat_to_euler_zyx(quat)), linear_velocity_m_s=t3(out.linear_m_s),
        angular_velocity_rad_s=t3(out.angular_rad_s), push_id=motion.push_id, push_phase=out.phase,
        push_t_s=out.push_t_s, push=motion.spec, yaw_rate_rad_s=out.yaw_rate_rad_s)
