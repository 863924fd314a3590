"""The control loop without any transport: one synchronised frame in, one command out.

``ControlLoop.step`` does, for each frame: contact detection against the
no-contact reference; the CLM on the actual frame (s_t); at first contact
s_ref = s_t; for d-FPC the predicted locations s_hat over the horizon from an
:data:`SHatPredictor` (TFM + CLM by default, or any callable such as an oracle
that rolls the simulator forward); the controller; and the command the bridge
gets (pivot = s_t, valid a few frames). A frame older than
``max_frame_age_ms`` is never acted on: its command is zero and already lapsed.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from protocol.messages import RobotState
from workstation.control.config import ContactConfig, ControllerConfig
from workstation.control.contact import ContactTracker
from workstation.control.controllers import ControlInput, Controller, make_controller, stem_shift_sign
from workstation.control.planning import planned_poses
from workstation.geometry import euler_zyx_to_quat

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]

DEFAULT_FRAME_PERIOD_S = 1.0 / 60.0
MIN_FRAME_PERIOD_S = 1.0 / 240.0  # bursts of late frames must not shrink a command's validity to nothing
MAX_FRAME_PERIOD_S = 0.1
MIN_PERIOD_SAMPLES = 5  # capture spacings seen before the measured frame period replaces the default


class Locator(Protocol):
    """The CLM: stem locations of frames against the no-contact reference."""

    def locate(self, frames: F32, reference: F32) -> npt.NDArray[np.floating]: ...


class FramePredictor(Protocol):
    """The TFM's fast path (``workstation.inference.Predictor``)."""

    def predict(self, frames: F32, poses: F32) -> F32: ...

    def locate(self, frames: F32, reference: F32) -> npt.NDArray[np.floating]: ...


class PoseScalerLike(Protocol):
    def transform(self, poses: npt.ArrayLike) -> F32: ...


@dataclass(frozen=True)
class PredictionRequest:
    """Everything a forward model may use to predict the horizon of one step."""

    frames: F32  # (c, 3, 64, 64) context frames, oldest first, the current one last
    poses: F64  # (c + h, 6) context poses then planned poses (x, y, z, yaw, pitch, roll), unscaled
    reference: F32  # (3, 64, 64) no-contact reference frame
    state: RobotState | None  # the robot state nearest the current frame
    frame_period_s: float
    capture_ns: int  # the current frame's capture instant (workstation clock)
    s_t: float | None = None  # the loop's CLM reading of the current frame; None: not read


def current_location(request: PredictionRequest, locator: Locator) -> float:
    """s_t of the request's current frame: the loop's reading when it made one, else ``locator``'s."""
    if request.s_t is not None:
        return request.s_t
    return float(np.asarray(locator.locate(request.frames[-1:], request.reference), float)[0])


@dataclass(frozen=True)
class SHatPrediction:
    s_hat: F64  # (h,) predicted stem locations
    frames: F32 | None = None  # (h, 3, 64, 64) predicted images when the model makes them


SHatPredictor = Callable[[PredictionRequest], "SHatPrediction | npt.NDArray[np.floating]"]


class ModelSHat:
    """TFM rollout then CLM on each predicted frame (thesis fig. 4.1); with a drift head,
    s_hat_k = s_t (the CLM on the current frame) + the head's drift_k, and no TFM rollout."""

    def __init__(self, predictor: FramePredictor, scaler: PoseScalerLike, drift: Any = None) -> None:
        self.predictor = predictor
        self.scaler = scaler
        self.drift = drift  # workstation.models.drift.DriftHead or None

    def __call__(self, request: PredictionRequest) -> SHatPrediction:
        if self.drift is not None:
            import torch

            context = torch.from_numpy(np.ascontiguousarray(request.frames, np.float32))[None]
            ref = torch.from_numpy(np.ascontiguousarray(request.reference, np.float32))[None]
            drift = self.drift.drift(context, ref)[0].numpy().astype(np.float64)
            return SHatPrediction(current_location(request, self.predictor) + drift)
        scaled = np.asarray(self.scaler.transform(request.poses), np.float32)  # (c+h, 6)
        step = getattr(self.predictor, "step", None)
        if step is not None:
            # One fused call (workstation.inference): rollout and CLM in a single graph.
            out = step(request.frames, scaled, request.reference)
            return SHatPrediction(np.asarray(out.s_pred, float), np.asarray(out.pred, np.float32))
        frames = np.asarray(self.predictor.predict(request.frames, scaled), np.float32)  # (h, 3, H, W)
        s_hat = np.asarray(self.predictor.locate(frames, request.reference), float)  # (h,)
        return SHatPrediction(s_hat, frames)


@dataclass(frozen=True)
class FrameInput:
    """One synchronised frame as the loop takes it."""

    seq: int
    capture_ns: int  # exposure instant on the workstation clock (after clock mapping)
    image: F32  # (3, 64, 64) model image in [0, 1] (workstation.models.preprocess)
    pose6: F64 | None  # robot pose at the exposure instant; None when sync found none
    orientation_xyzw: F64 | None = None  # the same pose's quaternion (for the sign)
    state: RobotState | None = None  # nearest robot state (push spec, phase, push_t_s)


@dataclass(frozen=True)
class StepResult:
    seq: int
    capture_ns: int
    yaw_rate_rad_s: float
    pivot: float
    valid_for_ms: float  # <= 0: lapsed (frame too old)
    in_contact: bool
    s_t: float | None
    s_ref: float | None
    s_hat: tuple[float, ...]
    error: tuple[float, ...]
    raw_rad_s: float
    contact_score: float | None
    compute_ms: float
    frame_age_ms: float
    predictions: F32 | None  # (h, 3, 64, 64) predicted frames, when a model made them
    events: tuple[str, ...]
    lapsed: bool


@dataclass(frozen=True)
class LoopConfig:
    context: int = 5  # c frames of context for the forward model
    horizon: int = 10  # h predicted steps


@dataclass
class ControlLoop:
    """Contact detection, localisation, prediction and control for a stream of frames."""

    controller_config: ControllerConfig
    contact_config: ContactConfig = field(default_factory=ContactConfig)
    locator: Locator | None = None
    s_hat_predictor: SHatPredictor | None = None
    loop_config: LoopConfig = field(default_factory=LoopConfig)
    controller: Controller = field(init=False)
    contact: ContactTracker = field(init=False)
    s_ref: float | None = field(init=False, default=None)
    steps: int = field(init=False, default=0)
    slips: int = field(init=False, default=0)
    _history: deque[tuple[F32, F64 | None, int]] = field(init=False)
    _push_id: int | None = field(init=False, default=None)
    _prev_s: tuple[float, float] | None = field(init=False, default=None)
    _periods: deque[float] = field(init=False)

    def __post_init__(self) -> None:
        self.controller = make_controller(self.controller_config)
        self.contact = ContactTracker(self.contact_config)
        self._history = deque(maxlen=self.loop_config.context)
        self._periods = deque(maxlen=30)
        if self.controller.needs_prediction and self.s_hat_predictor is None:
            raise ValueError("the d-FPC controller needs an s_hat predictor (TFM + CLM or an oracle)")
        self.controller_config.gains(self.loop_config.horizon)  # fail now on a gain/horizon mismatch

    @property
    def frame_period_s(self) -> float:
        """Median spacing of recent capture stamps, kept within 240 Hz .. 10 Hz.

        The nominal 60 Hz until :data:`MIN_PERIOD_SAMPLES` spacings are known: at start-up the
        first inference is slow and the frames it skips leave one long gap in the history, which
        as the median of one or two spacings would stretch every command's validity (3 frame
        periods) to the 10 Hz bound's 300 ms.
        """
        if len(self._periods) < MIN_PERIOD_SAMPLES:
            return DEFAULT_FRAME_PERIOD_S
        return min(max(float(np.median(self._periods)), MIN_FRAME_PERIOD_S), MAX_FRAME_PERIOD_S)

    def observe(self, frame: FrameInput) -> None:
        """Add a frame to the context without acting on it (a frame the live loop skipped)."""
        self._remember(frame)

    def _remember(self, frame: FrameInput) -> None:
        if self._history:
            dt = (frame.capture_ns - self._history[-1][2]) * 1e-9
            if 0.0 < dt < 1.0:
                self._periods.append(dt)
        self._history.append((frame.image, frame.pose6, frame.capture_ns))

    def step(self, frame: FrameInput, now_ns: int) -> StepResult:
        t0 = time.perf_counter()
        events: list[str] = []
        age_ms = (now_ns - frame.capture_ns) * 1e-6
        self._remember(frame)
        self.steps += 1
        state = frame.state
        if state is not None and state.push_id != self._push_id:
            if self._push_id is not None:
                self.contact.new_push()
                self.s_ref = None
                self.controller.reset()
            self._push_id = state.push_id
        had_reference = self.contact.reference is not None
        update = self.contact.update(frame.image)
        reference = self.contact.reference
        if reference is not None and not had_reference:
            events.append("no-contact reference captured")

        s_t: float | None = None
        if self.locator is not None and reference is not None:
            s_t = float(np.clip(np.asarray(
                self.locator.locate(frame.image[None], reference), float)[0], 0.0, 1.0))
        if update.first_contact:
            self.s_ref = s_t
            events.append(f"contact at s={s_t:.3f}" if s_t is not None else "contact")
        if update.regained:
            events.append("contact regained")
        if update.lost:
            events.append("contact lost")
        t_s = frame.capture_ns * 1e-9
        if s_t is not None and update.in_contact and self._prev_s is not None:
            dt = t_s - self._prev_s[1]
            if dt > 0 and abs(s_t - self._prev_s[0]) / dt > self.contact_config.slip_rate_per_s:
                self.slips += 1
                events.append(f"slip instance ds/dt={(s_t - self._prev_s[0]) / dt:+.2f}/s")
        self._prev_s = (s_t, t_s) if (s_t is not None and update.in_contact) else None

        s_hat: F64 | None = None
        predictions: F32 | None = None
        if (self.controller.needs_prediction and update.in_contact and reference is not None
                and self.s_hat_predictor is not None):
            request = self._request(frame, reference, s_t)
            if request is not None:
                result = self.s_hat_predictor(request)
                if isinstance(result, SHatPrediction):
                    s_hat, predictions = np.asarray(result.s_hat, float), result.frames
                else:
                    s_hat = np.asarray(result, float)
                s_hat = np.clip(s_hat, 0.0, 1.0)

        sign = self._sign(frame)
        out = self.controller.step(ControlInput(t_s, update.in_contact, s_t, self.s_ref, s_hat, sign,
                                                self.frame_period_s))
        lapsed = age_ms > self.controller_config.max_frame_age_ms
        action = out.action_rad_s
        valid_ms = self.controller_config.valid_frames * self.frame_period_s * 1e3
        if lapsed:
            # Never act on a stale frame: a zero, already-expired command answers it so a
            # lockstep bridge can move on while its watchdog holds the robot.
            action, valid_ms = 0.0, 0.0
            self.controller.reset()
            events.append(f"frame {frame.seq} is {age_ms:.0f} ms old: not acted on")
        pivot = s_t if s_t is not None else (self.s_ref if self.s_ref is not None else 0.5)
        compute_ms = (time.perf_counter() - t0) * 1e3
        return StepResult(
            seq=frame.seq, capture_ns=frame.capture_ns, yaw_rate_rad_s=action, pivot=pivot,
            valid_for_ms=valid_ms, in_contact=update.in_contact, s_t=s_t, s_ref=self.s_ref,
            s_hat=tuple(float(v) for v in s_hat) if s_hat is not None else (),
            error=out.error, raw_rad_s=out.raw_rad_s, contact_score=update.score,
            compute_ms=compute_ms, frame_age_ms=age_ms, predictions=predictions,
            events=tuple(events), lapsed=lapsed)

    def _sign(self, frame: FrameInput) -> float:
        forced = self.controller_config.stem_shift_sign
        if forced:
            return float(forced)
        q = frame.orientation_xyzw
        if q is None and frame.state is not None:
            q = np.asarray(frame.state.orientation_xyzw, float)
        if q is None:
            q = np.array([0.0, 0.0, 0.0, 1.0])
        direction = frame.state.push.direction if frame.state is not None and frame.state.push else 1
        return stem_shift_sign(q, direction)

    def _request(self, frame: FrameInput, reference: F32, s_t: float | None) -> PredictionRequest | None:
        c, h = self.loop_config.context, self.loop_config.horizon
        if len(self._history) < c or any(p is None for _, p, _ in self._history):
            return None
        frames = np.stack([img for img, _, _ in self._history]).astype(np.float32)  # (c, 3, H, W)
        context = np.stack([p for _, p, _ in self._history if p is not None])  # (c, 6)
        period = self.frame_period_s
        ahead = np.arange(1, h + 1, dtype=np.float64) * period
        q = frame.orientation_xyzw
        if q is None:
            q = pose6_to_quat(context[-1])
        plan = planned_poses(frame.state, context[-1][:3], q, ahead)  # (h, 6)
        poses = np.concatenate([context, plan])  # (c+h, 6)
        poses[:, 3:] = np.unwrap(poses[:, 3:], axis=0)  # Euler angles continuous over the window
        return PredictionRequest(frames, poses, reference, frame.state, period, frame.capture_ns, s_t)


def pose6_to_quat(p: F64) -> F64:
    return euler_zyx_to_quat(float(p[3]), float(p[4]), float(p[5]))
