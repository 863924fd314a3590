"""The ``[controller]`` and ``[contact]`` tables: gains, limits and thresholds (frozen, from TOML)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from protocol.settings import from_table, load_toml, section

# The ablations of d-FPC (docs/experiments.md, "Ablations"): each reads the same s_hat predictor
# as d-FPC and keeps one part of what it makes of it (workstation/control/controllers.py).
ABLATIONS = ("pd-rate", "dfpc-rate", "dfpc-pred")
# Predictive functional control on the folder's turn model (workstation/control/pfc.py), and its
# ablations: kind -> what the law keeps of the model (all of it; the turn's gain at the fit's mean
# state for every state; no drift forecast).
PFC_ABLATIONS = {"pfc": "none", "pfc-fixed-gain": "fixed-gain", "pfc-no-drift": "no-drift"}
PFC_KINDS = tuple(PFC_ABLATIONS)
CONTROLLERS = ("open-loop", "pd", "dfpc", *ABLATIONS, *PFC_KINDS)
PREDICTING = ("dfpc", *ABLATIONS)  # the laws that read s_hat
REFERENCES = ("current", "first-contact")
DERIVATIVES = ("auto", "time", "horizon")
S_HAT_SOURCES = ("auto", "drift", "tfm")
RESOLVED_DERIVATIVES = ("time", "horizon")  # what d-FPC runs with once the stack resolved "auto"
RESOLVED_S_HAT_SOURCES = ("drift", "tfm")


def _gains(values: tuple[float, ...], name: str) -> None:
    if not values or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name} must be a non-empty list of finite numbers, got {values}")


@dataclass(frozen=True)
class ControllerConfig:
    """Gains and limits of the residual yaw-rate controllers (thesis eq. 4.1-4.2, section 4.5)."""

    kind: str = "dfpc"  # open-loop | pd | dfpc | pfc, or an ablation (ABLATIONS, PFC_KINDS)
    # d-FPC: one gain per horizon step i = 1..h; a single value is used for every step.
    dfpc_kp: tuple[float, ...] = (0.5,)  # rad/s per unit of s, per horizon step
    dfpc_kd: tuple[float, ...] = (0.005,)  # rad per unit of s, per horizon step
    dfpc_reference: str = "current"  # current: e_i = s_hat_i - s_t (eq. 4.1); first-contact: - s_ref
    # Where d-FPC's s_hat comes from: "tfm" (the TFM's frames read by the CLM, thesis fig. 4.1),
    # "drift" (s_t + the model folder's drift head, workstation/models/drift.py), "auto" (drift
    # when the folder has a drift head, else tfm).
    dfpc_s_hat: str = "auto"
    # de_i/dt in eq. 4.2: "time" (e_i now minus e_i a step ago, as PD), "horizon" (the predicted
    # rate along the horizon, (s_hat_{i+1} - s_hat_i) / frame period; docs/experiments.md), "auto"
    # (horizon with the drift head's s_hat, time with the TFM's: its predicted rate is no use).
    dfpc_derivative: str = "auto"
    # PD tactile servo on e = s_t - s_ref
    pd_kp: float = 5.0  # rad/s per unit of s
    pd_kd: float = 0.05  # rad per unit of s
    # limits applied to A_t before it is sent (the bridge limits again)
    max_rate_rad_s: float = 0.6  # saturation of |A_t|
    max_accel_rad_s2: float = 8.0  # rate limit: |A_t - A_{t-1}| <= this * dt
    # +1: positive yaw about base Z moves the stem towards the tip; -1 towards the base;
    # 0: derive it from the finger's orientation and the push direction (docs/controller.md).
    stem_shift_sign: int = 0
    valid_frames: float = 3.0  # a command stays valid this many frame periods
    max_frame_age_ms: float = 100.0  # an older frame is never acted on (command lapses)
    max_derivative_dt_s: float = 0.2  # longer gaps between frames: derivative term off
    # s_t is the CLM's reading of the mean of the last n frames (1: the frame alone; at most the
    # TFM's context): the camera's noise averages down, for a lag of (n - 1) / 2 frames
    clm_frames: int = 1
    # PFC (workstation/control/pfc.py): the residual rates it tries (rad/s of g A; the command is
    # then saturated at max_rate_rad_s like every law's), the frames ahead where the predicted
    # error meets the reference trajectory, its time constant, the weight of a predicted slide,
    # and how often it plans (control steps; the choice is held between).
    pfc_candidates: tuple[float, ...] = (-1.0, -0.5, -0.25, 0.0, 0.25, 0.5, 1.0)
    pfc_points: tuple[int, ...] = (18, 27, 36)
    pfc_tau_s: float = 0.2
    pfc_rate_weight: float = 10.0
    pfc_every: int = 2

    def __post_init__(self) -> None:
        if self.kind not in CONTROLLERS:
            raise ValueError(f"kind must be one of {CONTROLLERS}, got {self.kind!r}")
        if self.dfpc_reference not in REFERENCES:
            raise ValueError(f"dfpc_reference must be one of {REFERENCES}, got {self.dfpc_reference!r}")
        if self.dfpc_s_hat not in S_HAT_SOURCES:
            raise ValueError(f"dfpc_s_hat must be one of {S_HAT_SOURCES}, got {self.dfpc_s_hat!r}")
        if self.dfpc_derivative not in DERIVATIVES:
            raise ValueError(f"dfpc_derivative must be one of {DERIVATIVES}, got {self.dfpc_derivative!r}")
        _gains(self.dfpc_kp, "dfpc_kp")
        _gains(self.dfpc_kd, "dfpc_kd")
        for name in ("pd_kp", "pd_kd"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite")
        for name in ("max_rate_rad_s", "max_accel_rad_s2", "valid_frames", "max_frame_age_ms",
                     "max_derivative_dt_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not isinstance(self.clm_frames, int) or self.clm_frames < 1:
            raise ValueError(f"clm_frames must be an integer >= 1, got {self.clm_frames!r}")
        c = self.pfc_candidates
        if len(c) < 3 or 0.0 not in c or len(set(c)) != len(c) or not all(math.isfinite(u) for u in c):
            raise ValueError(f"pfc_candidates: at least 3 distinct finite rates, 0 among them, got {c}")
        if not self.pfc_points or not all(isinstance(k, int) and k >= 1 for k in self.pfc_points) \
                or list(self.pfc_points) != sorted(set(self.pfc_points)):
            raise ValueError(f"pfc_points must be increasing frame counts >= 1, got {self.pfc_points}")
        if not (self.pfc_tau_s > 0 and math.isfinite(self.pfc_tau_s)) or not (
                self.pfc_rate_weight >= 0 and math.isfinite(self.pfc_rate_weight)):
            raise ValueError("pfc_tau_s must be > 0 and pfc_rate_weight >= 0, both finite")
        if not isinstance(self.pfc_every, int) or self.pfc_every < 1:
            raise ValueError(f"pfc_every must be an integer >= 1, got {self.pfc_every!r}")
        if self.stem_shift_sign not in (-1, 0, 1):
            raise ValueError(f"stem_shift_sign must be -1, 0 or 1, got {self.stem_shift_sign}")

    def gains(self, horizon: int) -> tuple[list[float], list[float]]:
        """(kp_i, kd_i) for i = 1..horizon; a one-element list broadcasts."""
        out = []
        for name, values in (("dfpc_kp", self.dfpc_kp), ("dfpc_kd", self.dfpc_kd)):
            if len(values) == 1:
                out.append([values[0]] * horizon)
            elif len(values) == horizon:
                out.append(list(values))
            else:
                raise ValueError(f"{name} has {len(values)} gains, the model's horizon is {horizon}")
        return out[0], out[1]


@dataclass(frozen=True)
class ContactConfig:
    """First contact / contact loss from the marker displacement against a no-contact frame."""

    reference_frames: int = 5  # frames averaged into the no-contact reference at start
    top_fraction: float = 0.05  # score = mean of this largest fraction of |frame - reference| pixels
    # The score's image: the camera's centre square at image_size x image_size (64: the models' own
    # image), its |frame - reference| map smoothed by a Gaussian of sigma blur_px pixels (0: none).
    image_size: int = 64
    blur_px: float = 0.0
    # frames averaged before the score: the mean of the last n frames against the reference (1:
    # the frame alone). The camera's noise averages down, a stem's dent stays; lag (n - 1) / 2 frames.
    score_frames: int = 1
    # Measured on the sim renderer through finger-edge's JPEG: ~0.006 untouched, 0.03 a few
    # frames (~0.02 N) after the touch, 0.1-0.14 pressed (docs/controller.md).
    on_score: float = 0.03  # score (images in [0, 1]) at or above which the stem touches
    off_score: float = 0.015  # score below which the stem has let go (hysteresis)
    on_frames: int = 2  # consecutive frames above on_score to declare contact
    off_frames: int = 3  # consecutive frames below off_score to declare contact lost
    slip_rate_per_s: float = 1.0  # |ds/dt| above this is a slip instance (thesis metric II, gamma)

    def __post_init__(self) -> None:
        if self.reference_frames < 1 or self.on_frames < 1 or self.off_frames < 1 or self.score_frames < 1:
            raise ValueError("reference_frames, score_frames, on_frames and off_frames must be >= 1")
        if not 16 <= self.image_size <= 1024:
            raise ValueError(f"image_size must be in 16..1024 pixels, got {self.image_size}")
        if not (math.isfinite(self.blur_px) and 0.0 <= self.blur_px <= self.image_size / 4):
            raise ValueError(f"blur_px must be in 0..image_size/4, got {self.blur_px}")
        if not 0.0 < self.top_fraction <= 1.0:
            raise ValueError(f"top_fraction must be in (0, 1], got {self.top_fraction}")
        if not 0.0 <= self.off_score < self.on_score:
            raise ValueError(f"need 0 <= off_score < on_score, got {self.off_score}, {self.on_score}")
        if self.slip_rate_per_s <= 0:
            raise ValueError(f"slip_rate_per_s must be > 0, got {self.slip_rate_per_s}")


def _layered(files: Sequence[Path], name: str) -> dict[str, Any]:
    table: dict[str, Any] = {}
    for path in files:
        table.update(section(load_toml(path), name, str(path)))
    return table


def load_control_config(path: str | Path | None, kind: str | None = None, *,
                        base: str | Path | None = None) -> tuple[ControllerConfig, ContactConfig]:
    """``[controller]`` and ``[contact]``: the defaults above, then ``base`` (the gains a model
    folder ships, its controller.toml), then ``path``'s tables laid over them key by key;
    ``kind`` (the CLI flag) wins over both. Bad values are a ConfigError naming the files."""
    files = [Path(p) for p in (base, path) if p is not None]
    where = " over ".join(str(p) for p in reversed(files)) or "defaults"
    controller = from_table(ControllerConfig, _layered(files, "controller"), f"{where} [controller]")
    contact = from_table(ContactConfig, _layered(files, "contact"), f"{where} [contact]")
    if kind is not None:
        controller = replace(controller, kind=kind)
    return controller, contact
