"""The control loop without any transport: one synchronised frame in, one command out.

``ControlLoop.step`` does, for each frame: contact detection against the
no-contact reference; the CLM on the actual frame (s_t); at first contact
s_ref = s_t; for d-FPC the predicted locations s_hat over the horizon from an
:data:`SHatPredictor` (TFM + CLM by default, or any callable such as an oracle
that rolls the simulator forward); the controller; and the command the bridge
gets (pivot = s_t, valid a few frames). A frame older than
``max_frame_age_ms`` is never acted on: its command is zero and already lapsed.

The loop is built by :mod:`workstation.control.stack`, which reads the model folder and the
config and decides once which :class:`SHatPredictor` d-FPC reads.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal, Protocol

import numpy as np
import numpy.typing as npt

from protocol.messages import YAW_COMMAND_MAX_VALID_MS, RobotState
from workstation.control.config import ContactConfig, ControllerConfig
from workstation.control.contact import ContactTracker, ContactUpdate
from workstation.control.controllers import (
    NOMINAL_FRAME_RATE_HZ,
    ControlInput,
    Controller,
    make_controller,
    stem_shift_sign,
)
from workstation.control.planning import planned_poses
from workstation.geometry import euler_zyx_to_quat

if TYPE_CHECKING:
    from workstation.control.pfc import TurnModel

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]

DEFAULT_FRAME_PERIOD_S = 1.0 / NOMINAL_FRAME_RATE_HZ
MIN_FRAME_PERIOD_S = 1.0 / 240.0  # bursts of late frames must not shrink a command's validity to nothing
MAX_FRAME_PERIOD_S = 0.1
MIN_PERIOD_SAMPLES = 5  # capture spacings seen before the measured frame period replaces the default


class Locator(Protocol):
    """The CLM: stem locations of frames against the no-contact reference."""

    def locate(self, frames: F32, reference: F32) -> npt.NDArray[np.floating]: ...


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


class SHatPredictor(Protocol):
    """The one seam d-FPC reads its predicted locations s_hat through: the TFM's frames read
    by the CLM, s_t + the drift head (workstation/control/stack.py), or the oracle
    (workstation/experiment/oracle.py). Which one is decided once, when the stack is built."""

    def __call__(self, request: PredictionRequest, /) -> SHatPrediction: ...


EventLevel = Literal["INFO", "WARN", "ERROR"]


@dataclass(frozen=True)
class Event:
    """Something the operator should see in the log and the Rerun text view, with its level."""

    text: str
    level: EventLevel = "INFO"


@dataclass(frozen=True)
class FrameInput:
    """One synchronised frame as the loop takes it."""

    seq: int
    capture_ns: int  # exposure instant on the workstation clock (after clock mapping)
    image: F32  # (3, 64, 64) model image in [0, 1] (workstation.models.preprocess)
    pose6: F64 | None  # robot pose at the exposure instant; None when sync found none
    orientation_xyzw: F64 | None = None  # the same pose's quaternion (for the sign)
    state: RobotState | None = None  # nearest robot state (push spec, phase, push_t_s)
    # the image the contact score is taken on when [contact] image_size is not the models' 64
    # (ControlStep.decode makes it); None: the model image
    contact_image: F32 | None = None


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
    events: tuple[Event, ...]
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
    turn_model: TurnModel | None = None  # what the pfc kinds plan with (the folder's turn.json)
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
        self.controller = make_controller(self.controller_config, self.turn_model)
        self.contact = ContactTracker(self.contact_config)
        self._history = deque(maxlen=self.loop_config.context)
        if self.controller_config.clm_frames > self.loop_config.context:
            raise ValueError(f"[controller] clm_frames ({self.controller_config.clm_frames}) must be at "
                             f"most the model's context ({self.loop_config.context})")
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
        events: list[Event] = []
        age_ms = (now_ns - frame.capture_ns) * 1e-6
        self._remember(frame)
        self.steps += 1
        self._follow_push(frame.state)
        had_reference = self.contact.reference is not None
        update = self.contact.update(frame.image, frame.contact_image)
        reference = self.contact.reference
        if reference is not None and not had_reference:
            events.append(Event("no-contact reference captured"))
        s_t: float | None = None
        if self.locator is not None and reference is not None:
            n = self.controller_config.clm_frames
            image = frame.image if n == 1 else \
                np.mean(np.stack([img for img, _, _ in list(self._history)[-n:]]), axis=0).astype(np.float32)
            s_t = float(np.clip(np.asarray(
                self.locator.locate(image[None], reference), float)[0], 0.0, 1.0))
        t_s = frame.capture_ns * 1e-9
        self._contact_events(update, s_t, t_s, events)
        s_hat: F64 | None = None
        predictions: F32 | None = None
        if (self.controller.needs_prediction and update.in_contact and reference is not None
                and self.s_hat_predictor is not None):
            request = self._request(frame, reference, s_t)
            if request is not None:
                result = self.s_hat_predictor(request)
                s_hat = np.clip(np.asarray(result.s_hat, float), 0.0, 1.0)
                predictions = result.frames
        out = self.controller.step(ControlInput(t_s, update.in_contact, s_t, self.s_ref, s_hat,
                                                self._sign(frame), self.frame_period_s))
        lapsed = age_ms > self.controller_config.max_frame_age_ms
        action = out.action_rad_s
        # A few frame periods, never more than the bridge accepts (a slow camera would otherwise
        # have every command rejected).
        valid_ms = min(self.controller_config.valid_frames * self.frame_period_s * 1e3,
                       YAW_COMMAND_MAX_VALID_MS)
        if lapsed:
            # Never act on a stale frame: a zero, already-expired command answers it so a
            # lockstep bridge can move on while its watchdog holds the robot.
            action, valid_ms = 0.0, 0.0
            self.controller.reset()
            events.append(Event(f"frame {frame.seq} is {age_ms:.0f} ms old: not acted on", "WARN"))
        pivot = s_t if s_t is not None else (self.s_ref if self.s_ref is not None else 0.5)
        return StepResult(
            seq=frame.seq, capture_ns=frame.capture_ns, yaw_rate_rad_s=action, pivot=pivot,
            valid_for_ms=valid_ms, in_contact=update.in_contact, s_t=s_t, s_ref=self.s_ref,
            s_hat=tuple(float(v) for v in s_hat) if s_hat is not None else (),
            error=out.error, raw_rad_s=out.raw_rad_s, contact_score=update.score,
            compute_ms=(time.perf_counter() - t0) * 1e3, frame_age_ms=age_ms, predictions=predictions,
            events=tuple(events), lapsed=lapsed)

    def _follow_push(self, state: RobotState | None) -> None:
        """A new push (a new push_id in the robot state) starts contact and control afresh."""
        if state is not None and state.push_id != self._push_id:
            if self._push_id is not None:
                self.contact.new_push()
                self.s_ref = None
                self.controller.reset()
            self._push_id = state.push_id

    def _contact_events(self, update: ContactUpdate, s_t: float | None, t_s: float,
                        events: list[Event]) -> None:
        """s_ref at first contact; contact and slip-instance events (thesis metric II, gamma)."""
        if update.first_contact:
            self.s_ref = s_t
            events.append(Event(f"contact at s={s_t:.3f}" if s_t is not None else "contact"))
        if update.regained:
            events.append(Event("contact regained"))
        if update.lost:
            events.append(Event("contact lost", "WARN"))
        if s_t is not None and update.in_contact and self._prev_s is not None:
            dt = t_s - self._prev_s[1]
            if dt > 0 and abs(s_t - self._prev_s[0]) / dt > self.contact_config.slip_rate_per_s:
                self.slips += 1
                events.append(Event(f"slip instance ds/dt={(s_t - self._prev_s[0]) / dt:+.2f}/s", "WARN"))
        self._prev_s = (s_t, t_s) if (s_t is not None and update.in_contact) else None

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
