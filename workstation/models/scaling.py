"""Min-max scaling of the 6-D robot pose the TFM is conditioned on, stored as ``scalers.json``.

A pose is (x, y, z) in metres and the zyx Euler angles (yaw, pitch, roll) in radians
of the finger frame in the robot base frame. The scaler is fitted on the training
set and travels with the weights: a model sees poses only through the scaler it was
trained with. The lab's code scaled actions to [-1, 1], and so do we by default.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

POSE_FIELDS = ("x_m", "y_m", "z_m", "yaw_rad", "pitch_rad", "roll_rad")
POSE_DIM = len(POSE_FIELDS)
SCALER_FORMAT = 1  # bump when the JSON layout changes


class ScalerError(ValueError):
    """A scaler's JSON or input array is invalid; the message says what was wrong."""


def _vector(value: Any, name: str, dim: int) -> npt.NDArray[np.float64]:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ScalerError(f"{name} must be {dim} numbers, got {value!r}") from exc
    if arr.shape != (dim,):
        raise ScalerError(f"{name} must have {dim} entries, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ScalerError(f"{name} must be finite, got {arr.tolist()}")
    return arr


@dataclass(frozen=True)
class PoseScaler:
    """x_scaled = low + (x - data_min) * (high - low) / (data_max - data_min), per component."""

    data_min: tuple[float, ...]  # per-component minimum seen in training (m or rad)
    data_max: tuple[float, ...]  # per-component maximum seen in training (m or rad)
    feature_range: tuple[float, float] = (-1.0, 1.0)  # (low, high) of the scaled values

    def __post_init__(self) -> None:
        dim = len(self.data_min)
        if dim == 0:
            raise ScalerError("data_min is empty")
        lo = _vector(self.data_min, "data_min", dim)
        hi = _vector(self.data_max, "data_max", dim)
        if np.any(hi < lo):
            raise ScalerError(f"data_max {hi.tolist()} is below data_min {lo.tolist()}")
        low, high = _vector(self.feature_range, "feature_range", 2)
        if not low < high:
            raise ScalerError(f"feature_range must be (low, high) with low < high, got {self.feature_range}")

    @property
    def dim(self) -> int:
        return len(self.data_min)

    @classmethod
    def fit(cls, poses: npt.ArrayLike, feature_range: tuple[float, float] = (-1.0, 1.0)) -> PoseScaler:
        arr = np.asarray(poses, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[0] == 0:
            raise ScalerError(f"fit expects an (N, dim) array with N >= 1, got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ScalerError("fit got NaN or infinite poses")
        return cls(tuple(float(v) for v in arr.min(axis=0)), tuple(float(v) for v in arr.max(axis=0)),
                   (float(feature_range[0]), float(feature_range[1])))

    def _scale(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        lo = np.asarray(self.data_min)
        span = np.asarray(self.data_max) - lo
        # A component that never moved in training (span 0) maps to `low`, as scikit-learn does.
        span = np.where(span > 0, span, 1.0)
        low, high = self.feature_range
        scale = (high - low) / span
        return scale, low - lo * scale

    def transform(self, poses: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """(..., dim) poses -> scaled float32 of the same shape (not clipped: a model may see beyond)."""
        arr = np.asarray(poses, dtype=np.float64)
        if arr.ndim == 0 or arr.shape[-1] != self.dim:
            raise ScalerError(f"expected (..., {self.dim}) poses, got shape {arr.shape}")
        scale, offset = self._scale()
        return (arr * scale + offset).astype(np.float32)

    def inverse_transform(self, scaled: npt.ArrayLike) -> npt.NDArray[np.float64]:
        arr = np.asarray(scaled, dtype=np.float64)
        if arr.ndim == 0 or arr.shape[-1] != self.dim:
            raise ScalerError(f"expected (..., {self.dim}) values, got shape {arr.shape}")
        scale, offset = self._scale()
        return (arr - offset) / scale

    def to_json(self) -> str:
        return json.dumps({"format": SCALER_FORMAT, "kind": "minmax", "fields": list(POSE_FIELDS)
                           if self.dim == POSE_DIM else None, "data_min": list(self.data_min),
                           "data_max": list(self.data_max), "feature_range": list(self.feature_range)},
                          indent=2)

    @classmethod
    def from_json(cls, text: str) -> PoseScaler:
        try:
            obj = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ScalerError(f"scaler is not valid JSON: {exc}") from None
        if not isinstance(obj, dict):
            raise ScalerError("scaler JSON must be an object")
        if obj.get("format") != SCALER_FORMAT or obj.get("kind") != "minmax":
            raise ScalerError(f"unsupported scaler format/kind {obj.get('format')!r}/{obj.get('kind')!r}")
        for key in ("data_min", "data_max", "feature_range"):
            if not isinstance(obj.get(key), list):
                raise ScalerError(f"scaler JSON lacks the list {key!r}")
        if any(isinstance(v, bool) or not isinstance(v, int | float)
               for key in ("data_min", "data_max", "feature_range") for v in obj[key]):
            raise ScalerError("scaler values must be numbers")
        if len(obj["data_min"]) != len(obj["data_max"]):
            raise ScalerError("data_min and data_max differ in length")
        fr = obj["feature_range"]
        if len(fr) != 2:
            raise ScalerError(f"feature_range must have 2 entries, got {fr}")
        return cls(tuple(float(v) for v in obj["data_min"]), tuple(float(v) for v in obj["data_max"]),
                   (float(fr[0]), float(fr[1])))
