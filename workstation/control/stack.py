"""One way to build the control stack: a model folder and a config in, a control loop out.

``tfm-workstation run`` (commands/run.py), the experiment runner and ``bench`` build their
controller here and nowhere else:

1. :func:`load_models` loads the model folder (TFM, CLM, optional drift head) through the
   inference seam (:mod:`workstation.models.inference`: eager or exported, the drift head
   included) into :class:`Models`.
2. :func:`load_control_config` lays the folder's ``controller.toml`` (the gains the models were
   tuned with) over the defaults, then the user's ``--config`` over that, key by key.
3. :func:`build_stack` decides once which :class:`SHatPredictor` d-FPC reads: ``dfpc_s_hat =
   "auto"`` is the drift head when the folder has one, else the TFM's frames read by the CLM,
   and ``dfpc_derivative = "auto"`` follows it (horizon with the drift head, time with the TFM).
   The :class:`ControlStack` it returns holds only resolved settings.
4. :class:`ControlStep` is the single path from a TactileFrame to a YawCommand: decode the
   JPEG, the model image, :meth:`ControlLoop.step`, the command.

Nothing here imports torch at module level; the inference seam is imported when a folder is
loaded.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np
import numpy.typing as npt

from protocol.images import frame_image
from protocol.messages import RobotState, TactileFrame, YawCommand
from workstation.control.config import (
    PFC_KINDS,
    PREDICTING,
    RESOLVED_S_HAT_SOURCES,
    ContactConfig,
    ControllerConfig,
    load_control_config,
)
from workstation.control.loop import (
    ControlLoop,
    FrameInput,
    Locator,
    LoopConfig,
    PredictionRequest,
    SHatPrediction,
    SHatPredictor,
    StepResult,
    current_location,
)
from workstation.models import DEFAULT_MODEL_DIR
from workstation.models.preprocess import MODEL_IMAGE_SIZE, to_model_image

if TYPE_CHECKING:
    from workstation.control.pfc import TurnModel
    from workstation.models.folder import ModelBundle

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]


class ModelMissing(RuntimeError):
    """The controller needs a model folder that is not there; the message says what to do."""


class StepOutput(Protocol):
    """One fused TFM + CLM call (``workstation.models.inference.StepResult``)."""

    @property
    def pred(self) -> F32: ...  # (h, 3, H, W) predicted frames
    @property
    def s_pred(self) -> F32: ...  # (h,) the CLM on each predicted frame
    @property
    def s_now(self) -> float: ...  # the CLM on the current frame


class ModelPredictor(Protocol):
    """What the control stack needs of ``workstation.models.inference.Predictor``."""

    backend: str
    precision: str

    def locate(self, frames: F32, reference: F32) -> F32: ...
    def step(self, frames: F32, poses: F32, reference: F32) -> StepOutput: ...
    def drift(self, frames: F32, reference: F32) -> F32: ...
    def warm_up(self, graphs: Sequence[str] | None = None) -> None: ...


class PoseScalerLike(Protocol):
    def transform(self, poses: npt.ArrayLike) -> F32: ...


class TFMSHat:
    """s_hat from the TFM's predicted frames read by the CLM (thesis fig. 4.1), one fused call."""

    def __init__(self, predictor: ModelPredictor, scaler: PoseScalerLike) -> None:
        self.predictor = predictor
        self.scaler = scaler

    def __call__(self, request: PredictionRequest) -> SHatPrediction:
        scaled = np.asarray(self.scaler.transform(request.poses), np.float32)  # (c+h, 6)
        out = self.predictor.step(request.frames, scaled, request.reference)
        return SHatPrediction(np.asarray(out.s_pred, float), np.asarray(out.pred, np.float32))


class DriftSHat:
    """s_hat_k = s_t (the CLM on the current frame) + drift_k (the folder's drift head)."""

    def __init__(self, predictor: ModelPredictor) -> None:
        self.predictor = predictor

    def __call__(self, request: PredictionRequest) -> SHatPrediction:
        drift = np.asarray(self.predictor.drift(request.frames, request.reference), np.float64)
        return SHatPrediction(current_location(request, self.predictor) + drift)


@dataclass(frozen=True)
class Models:
    """One model folder behind the inference seam, loaded once for every loop built on it."""

    predictor: ModelPredictor  # the CLM (s_t), the TFM + CLM step and the drift head
    scaler: PoseScalerLike  # poses -> the TFM's input scale
    has_drift: bool
    context: int
    horizon: int
    path: Path | None = None  # the folder; None for in-memory weights (bench's random ones)
    turn: TurnModel | None = None  # the PFC's turn model (the folder's turn.json), when it has one

    @property
    def backend(self) -> str:
        return self.predictor.backend

    @property
    def precision(self) -> str:
        return self.predictor.precision

    def s_hat(self, source: str) -> SHatPredictor:
        """The predictor for a resolved ``dfpc_s_hat`` ("drift" or "tfm")."""
        if source not in RESOLVED_S_HAT_SOURCES:
            raise ValueError(f"s_hat source must be one of {RESOLVED_S_HAT_SOURCES}, got {source!r}")
        if source == "drift":
            if not self.has_drift:
                raise ValueError("dfpc_s_hat = \"drift\" but the model folder has no drift head "
                                 "(train one: tfm-workstation train drift)")
            return DriftSHat(self.predictor)
        return TFMSHat(self.predictor, self.scaler)


def load_models(model_dir: Path | None = None, backend: str = "auto", threads: int | None = None, *,
                precision: str = "default", cache_dir: Path | None = None) -> Models:
    """The model folder (the shipped default when None) through the inference fast path.

    Raises ModelMissing when there is no folder, ModelFolderError / InferenceError (both
    naming the cause) when it cannot be used.
    """
    from workstation.models.folder import MANIFEST, load_model_folder
    from workstation.models.inference import make_predictor

    folder = model_dir or DEFAULT_MODEL_DIR
    if not (folder / MANIFEST).is_file():
        raise ModelMissing(f"no model folder at {folder}")
    bundle = load_model_folder(folder)
    return models_from(bundle, make_predictor(bundle, backend, precision=precision, threads=threads,
                                              cache_dir=cache_dir))


def load_turn(folder: Path) -> TurnModel | None:
    """The folder's turn model (signed in its manifest), or None when it has none; a bad one is a
    ModelFolderError naming the file."""
    from workstation.control.pfc import TurnModel, TurnModelError
    from workstation.models.folder import ModelFolderError, turn_model_path

    path = turn_model_path(folder)
    if path is None:
        return None
    try:
        return TurnModel.load(path)
    except TurnModelError as exc:
        raise ModelFolderError(str(exc)) from None


def models_from(bundle: ModelBundle, predictor: ModelPredictor) -> Models:
    """:class:`Models` for a loaded bundle and the predictor made for it."""
    return Models(predictor=predictor, scaler=bundle.scaler, has_drift=bundle.drift is not None,
                  context=bundle.tfm_config.context, horizon=bundle.tfm_config.horizon, path=bundle.path,
                  turn=load_turn(bundle.path) if bundle.path is not None else None)


def folder_gains(model_dir: Path | None) -> Path | None:
    """The gains a model folder was tuned with (its controller.toml), or None when it has none."""
    from workstation.models.folder import MANIFEST, controller_tables_path

    folder = model_dir or DEFAULT_MODEL_DIR
    if not (folder / MANIFEST).is_file():
        return None
    return controller_tables_path(folder)


def resolve_prediction(config: ControllerConfig, has_drift: bool) -> ControllerConfig:
    """``dfpc_s_hat`` and ``dfpc_derivative`` made concrete for a model folder with (or without)
    a drift head; asking for the drift head of a folder that has none is an error."""
    source = config.dfpc_s_hat
    if source == "auto":
        source = "drift" if has_drift else "tfm"
    if source == "drift" and not has_drift:
        raise ValueError("dfpc_s_hat = \"drift\" but the model folder has no drift head "
                         "(train one: tfm-workstation train drift)")
    derivative = config.dfpc_derivative
    if derivative == "auto":
        derivative = "horizon" if source == "drift" else "time"
    return replace(config, dfpc_s_hat=source, dfpc_derivative=derivative)


@dataclass(frozen=True)
class ControlStack:
    """Resolved settings and the loaded models: every control loop of a process is built from it."""

    controller: ControllerConfig  # dfpc_s_hat and dfpc_derivative resolved ("auto" never here)
    contact: ContactConfig
    models: Models | None  # None: no model folder (open loop only)
    s_hat: SHatPredictor | None  # what d-FPC reads, chosen once; None without models

    @property
    def loop_config(self) -> LoopConfig:
        if self.models is None:
            return LoopConfig()
        return LoopConfig(context=self.models.context, horizon=self.models.horizon)

    @property
    def locator(self) -> Locator | None:
        return self.models.predictor if self.models is not None else None

    def graphs(self) -> tuple[str, ...]:
        """The exported graphs the configured controller runs: warm them up before the first
        frame, or the first contact waits for an export and compile (seconds)."""
        if self.models is None:
            return ()
        if self.controller.kind not in PREDICTING:
            return ("clm",)  # s_t, reported by every controller
        return ("clm", "drift") if self.controller.dfpc_s_hat == "drift" else ("clm", "encoder", "step")

    def loop(self, kind: str | None = None, *, s_hat: SHatPredictor | None = None,
             locator: Locator | None = None) -> ControlLoop:
        """A fresh loop for controller ``kind`` (default: the config's); ``s_hat`` and ``locator``
        replace the model folder's (the oracle, a diagnostic s_t)."""
        config = replace(self.controller, kind=kind or self.controller.kind)
        if locator is None:
            locator = self.locator
        if s_hat is None and config.kind in PREDICTING:
            s_hat = self.s_hat
        if config.kind in PREDICTING and s_hat is None:
            raise ValueError(f"{config.kind} needs a model folder (TFM + CLM) or another forward model")
        if config.kind != "open-loop" and locator is None:
            raise ValueError(f"{config.kind} needs the CLM of a model folder for s_t")
        turn = self.models.turn if self.models is not None else None
        if config.kind in PFC_KINDS and turn is None:
            raise ValueError(f"{config.kind} needs a model folder with a turn model "
                             "(train one: tfm-workstation train turn)")
        return ControlLoop(config, self.contact, locator=locator, s_hat_predictor=s_hat,
                           loop_config=self.loop_config, turn_model=turn)


def thesis_chain(stack: ControlStack) -> ControlStack:
    """The same models and gains with the thesis's chain for d-FPC (fig. 4.1): s_hat from the
    TFM's predicted frames read by the CLM, de_i/dt in time (eq. 4.2): the row beside whatever
    the folder's d-FPC reads by default."""
    if stack.models is None:
        raise ValueError("the thesis's chain needs a model folder (TFM + CLM)")
    chain = replace(stack.controller, dfpc_s_hat="tfm", dfpc_derivative="time")
    return ControlStack(chain, stack.contact, stack.models, stack.models.s_hat("tfm"))


def build_stack(models: Models | None, controller: ControllerConfig | None = None,
                contact: ContactConfig | None = None) -> ControlStack:
    """Resolve which s_hat d-FPC reads (and its derivative) once, for these models."""
    resolved = resolve_prediction(controller or ControllerConfig(), models is not None and models.has_drift)
    s_hat = models.s_hat(resolved.dfpc_s_hat) if models is not None else None
    return ControlStack(resolved, contact or ContactConfig(), models, s_hat)


def load_stack(models: Models | None, config: Path | None = None, kind: str | None = None,
               model_dir: Path | None = None) -> ControlStack:
    """The stack for ``models``: the folder's tuned gains, ``config`` laid over them, ``kind`` over
    both. ``model_dir`` names the folder whose gains to take when ``models`` is None."""
    base = folder_gains(models.path if models is not None else model_dir)
    controller, contact = load_control_config(config, kind, base=base)
    return build_stack(models, controller, contact)


@dataclass(frozen=True)
class Answer:
    """One frame's answer: the loop's result, the command for it and what was computed on the way."""

    result: StepResult
    command: YawCommand
    frame: FrameInput
    bgr: U8  # the decoded camera image
    compute_ms: float  # decode to command, wall clock


class ControlStep:
    """Frame -> command: the one place a TactileFrame becomes a YawCommand (run, experiment, bench)."""

    def __init__(self, loop: ControlLoop, robot_id: str) -> None:
        self.loop = loop
        self.robot_id = robot_id

    def decode(self, frame: TactileFrame, capture_ns: int, pose6: F64 | None = None,
               orientation_xyzw: F64 | None = None, state: RobotState | None = None
               ) -> tuple[FrameInput, U8]:
        """The loop's input for a received frame; raises protocol.codec.DecodeError on a bad image."""
        bgr = frame_image(frame)
        size = self.loop.contact_config.image_size
        contact_image = to_model_image(bgr, size) if size != MODEL_IMAGE_SIZE else None
        return FrameInput(seq=frame.seq, capture_ns=capture_ns, image=to_model_image(bgr), pose6=pose6,
                          orientation_xyzw=orientation_xyzw, state=state, contact_image=contact_image), bgr

    def __call__(self, frame: TactileFrame, *, capture_ns: int, now_ns: int, seq: int,
                 stamp: int | Callable[[float], int], pose6: F64 | None = None,
                 orientation_xyzw: F64 | None = None, state: RobotState | None = None) -> Answer:
        """Decode, step the loop, and the command, stamped ``stamp`` (or ``stamp(compute_ms)``:
        a lockstep bridge applies a command at its stamp, so sim time may include the compute)."""
        t0 = time.perf_counter()
        frame_in, bgr = self.decode(frame, capture_ns, pose6, orientation_xyzw, state)
        result = self.loop.step(frame_in, now_ns)
        compute_ms = (time.perf_counter() - t0) * 1e3
        stamp_ns = stamp(compute_ms) if callable(stamp) else stamp
        command = YawCommand(robot_id=self.robot_id, seq=seq, stamp_wall_ns=stamp_ns,
                             yaw_rate_rad_s=result.yaw_rate_rad_s, pivot=result.pivot,
                             valid_for_ms=result.valid_for_ms, frame_seq=frame.seq,
                             frame_capture_wall_ns=frame.capture_wall_ns)
        return Answer(result, command, frame_in, bgr, compute_ms)
