"""Rerun output of the controller: what it saw, predicted, decided and did.

Entity paths (``{f}`` = finger id):

- ``{f}/image``: the tactile frame as captured (decoded, ``rr.Image``);
  ``{f}/model``: the same at model resolution; ``{f}/pred/k01..k10``: the frames
  the TFM predicted at this step; ``{f}/check/k01..k10``: when a frame arrives, the
  prediction made k frames earlier for it, to set beside ``{f}/model``.
- ``{f}/s/t``, ``{f}/s/ref``, ``{f}/s/pred/k01..k10`` (each logged at the time it
  predicts, so it overlays ``s/t``), ``{f}/s/truth`` (sim ground truth);
  ``{f}/contact/score``.
- ``ctrl/error`` (one series per horizon step), ``ctrl/yaw/command``,
  ``ctrl/yaw/raw``, ``ctrl/yaw/applied`` (what the bridge reports applying).
- ``latency/compute_ms``, ``latency/frame_age_ms``, ``latency/skipped``,
  ``latency/clock_error_ms``.
- ``world/robot/ee`` (transform of F), ``world/robot/ee/finger`` (its axis),
  ``world/robot/ee/contact`` (s_t on the axis), ``world/sim/stem`` and
  ``world/sim/contact`` (sim ground truth).
- ``events``: a text log (contact, slip instance, contact lost, skipped frames,
  decode errors).

Timelines: ``capture`` (the frame's exposure instant, workstation clock) and
``frame`` (the finger's frame sequence number).
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import rerun as rr
import rerun.blueprint as rrb

from protocol.messages import RobotState, SimCameraFrame
from workstation.geometry import FINGER_LENGTH_M, quat_to_matrix

log = logging.getLogger(__name__)

RERUN_KINDS = ("none", "spawn", "save", "serve", "connect")
DEFAULT_GRPC_PORT = 9876


@dataclass(frozen=True)
class RerunSpec:
    """One ``--rerun`` value: spawn | save:FILE | serve[:PORT] | connect:URL | none."""

    kind: str
    path: Path | None = None
    port: int = DEFAULT_GRPC_PORT
    url: str | None = None

    @classmethod
    def parse(cls, text: str) -> RerunSpec:
        kind, _, rest = text.partition(":")
        if kind == "none" and not rest:
            return cls("none")
        if kind == "spawn" and not rest:
            return cls("spawn")
        if kind == "save":
            if not rest:
                raise ValueError("--rerun save needs a file: save:run.rrd")
            return cls("save", path=Path(rest))
        if kind == "serve":
            if not rest:
                return cls("serve")
            if not rest.isdigit() or not 0 < int(rest) < 65536:
                raise ValueError(f"--rerun serve:PORT needs a port 1..65535, got {rest!r}")
            return cls("serve", port=int(rest))
        if kind == "connect":
            if not rest:
                raise ValueError("--rerun connect needs a URL: connect:rerun+http://127.0.0.1:9876/proxy")
            return cls("connect", url=rest)
        raise ValueError(f"--rerun must be spawn, save:FILE, serve[:PORT], connect:URL or none, "
                         f"got {text!r}")


def blueprint(finger_id: str, horizon: int) -> rrb.Blueprint:
    f = finger_id
    preds = [rrb.Spatial2DView(origin=f"{f}/pred/k{k:02d}", name=f"pred k{k}") for k in range(1, horizon + 1)]
    checks = [rrb.Spatial2DView(origin=f"{f}/model", name="actual")] + [
        rrb.Spatial2DView(origin=f"{f}/check/k{k:02d}", name=f"predicted {k} ago")
        for k in (1, max(1, horizon // 2), horizon)]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin=f"{f}/image", name="tactile image"),
                rrb.Grid(*checks, grid_columns=4, name="prediction vs actual"),
                rrb.Grid(*preds, grid_columns=5, name="predicted frames"),
                row_shares=[2, 1, 1],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin=f"{f}/s", name="stem location s"),
                rrb.TimeSeriesView(origin="ctrl/error", name="error e_i"),
                rrb.TimeSeriesView(origin="ctrl/yaw", name="yaw rate (rad/s)"),
                rrb.TimeSeriesView(origin="latency", name="latency (ms)"),
            ),
            rrb.Vertical(
                rrb.Spatial3DView(origin="world", name="robot"),
                rrb.TextLogView(origin="events", name="events"),
            ),
            column_shares=[2, 2, 1.5],
        ),
        collapse_panels=True,
    )


def _image_hwc(chw: npt.NDArray[Any]) -> npt.NDArray[np.uint8]:
    """(3, H, W) float RGB in [0, 1] -> (H, W, 3) uint8 RGB."""
    return np.ascontiguousarray((np.clip(chw, 0.0, 1.0).transpose(1, 2, 0) * 255.0 + 0.5).astype(np.uint8))


class RerunLogger:
    """Everything the controller shows in Rerun; one recording, one blueprint sent once."""

    def __init__(self, specs: list[RerunSpec], finger_id: str = "finger0", horizon: int = 10,
                 application_id: str = "tfm-workstation") -> None:
        self.finger_id = finger_id
        self.horizon = horizon
        self.rec = rr.RecordingStream(application_id)
        self.serve_url: str | None = None
        bp = blueprint(finger_id, horizon)
        sinks: list[Any] = []
        for spec in specs:
            if spec.kind == "save":
                assert spec.path is not None
                spec.path.parent.mkdir(parents=True, exist_ok=True)
                sinks.append(rr.FileSink(str(spec.path)))
            elif spec.kind == "serve":
                # rerun's own default binds every interface: keep the viewer on this machine.
                sinks.append(rr.GrpcServerSink(bind_ip="127.0.0.1", port=spec.port))
                self.serve_url = f"rerun+http://127.0.0.1:{spec.port}/proxy"
            elif spec.kind == "connect":
                sinks.append(rr.GrpcSink(spec.url))
            elif spec.kind == "spawn":
                # Starts a native viewer listening on the default port, then streams to it.
                self.rec.spawn(connect=False)
                sinks.append(rr.GrpcSink())
        if sinks:
            self.rec.set_sinks(*sinks, default_blueprint=bp)
            self.rec.send_blueprint(bp)
        self.enabled = bool(sinks)
        self._pending_pred: deque[tuple[int, npt.NDArray[np.float32]]] = deque(maxlen=horizon)
        self._pose: tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]] | None = None
        self._static_logged = False
        if self.serve_url:
            log.info("rerun: serving on %s (open it with: rerun --connect %s)", self.serve_url,
                     self.serve_url)

    # -- time -------------------------------------------------------------------------
    def _at(self, seq: int, capture_ns: int) -> None:
        self.rec.set_time("capture", timestamp=np.datetime64(int(capture_ns), "ns"))
        self.rec.set_time("frame", sequence=int(seq))

    # -- logging ------------------------------------------------------------------------
    def frame(self, seq: int, capture_ns: int, bgr: npt.NDArray[np.uint8] | None,
              model_image: npt.NDArray[np.float32] | None) -> None:
        if not self.enabled:
            return
        f = self.finger_id
        self._at(seq, capture_ns)
        if bgr is not None:
            self.rec.log(f"{f}/image", rr.Image(bgr, color_model="BGR"))
        if model_image is not None:
            self.rec.log(f"{f}/model", rr.Image(_image_hwc(model_image)))
            for made_at, frames in self._pending_pred:
                k = seq - made_at
                if 1 <= k <= len(frames):
                    self.rec.log(f"{f}/check/k{k:02d}", rr.Image(_image_hwc(frames[k - 1])))

    def step(self, seq: int, capture_ns: int, *, s_t: float | None, s_ref: float | None,
             s_hat: tuple[float, ...], error: tuple[float, ...], command_rad_s: float, raw_rad_s: float,
             contact_score: float | None, compute_ms: float, frame_age_ms: float, skipped: int,
             predictions: npt.NDArray[np.float32] | None, frame_period_s: float) -> None:
        if not self.enabled:
            return
        f = self.finger_id
        self._at(seq, capture_ns)
        if s_t is not None:
            self.rec.log(f"{f}/s/t", rr.Scalars([s_t]))
        if s_ref is not None:
            self.rec.log(f"{f}/s/ref", rr.Scalars([s_ref]))
        if contact_score is not None:
            self.rec.log(f"{f}/contact/score", rr.Scalars([contact_score]))
        if error:
            self.rec.log("ctrl/error", rr.Scalars(list(error)))
        self.rec.log("ctrl/yaw/command", rr.Scalars([command_rad_s]))
        self.rec.log("ctrl/yaw/raw", rr.Scalars([raw_rad_s]))
        self.rec.log("latency/compute_ms", rr.Scalars([compute_ms]))
        self.rec.log("latency/frame_age_ms", rr.Scalars([frame_age_ms]))
        self.rec.log("latency/skipped", rr.Scalars([float(skipped)]))
        if predictions is not None:
            for k, img in enumerate(predictions, start=1):
                self.rec.log(f"{f}/pred/k{k:02d}", rr.Image(_image_hwc(img)))
            self._pending_pred.append((seq, predictions))
        if s_t is not None and self._pose is not None:
            self.rec.log("world/robot/ee/contact",
                         rr.Points3D([[s_t * FINGER_LENGTH_M, 0.0, 0.0]], radii=0.002,
                                     colors=[[255, 80, 0]]))
        for k, value in enumerate(s_hat, start=1):
            # Logged at the instant it predicts, so the fan overlays s/t when that arrives.
            self.rec.set_time("capture", timestamp=np.datetime64(
                int(capture_ns + k * frame_period_s * 1e9), "ns"))
            self.rec.set_time("frame", sequence=seq + k)
            self.rec.log(f"{f}/s/pred/k{k:02d}", rr.Scalars([value]))

    def robot(self, seq: int, capture_ns: int, state: RobotState) -> None:
        if not self.enabled:
            return
        self._at(seq, capture_ns)
        if not self._static_logged:
            self.rec.log("world/robot/ee/finger", rr.LineStrips3D(
                [[[0.0, 0.0, 0.0], [FINGER_LENGTH_M, 0.0, 0.0]]], radii=0.004, colors=[[200, 200, 210]]),
                static=True)
            self._static_logged = True
        p = np.asarray(state.position_m, float)
        q = np.asarray(state.orientation_xyzw, float)
        self._pose = (p, q)
        self.rec.log("world/robot/ee", rr.Transform3D(translation=p, quaternion=rr.Quaternion(xyzw=q)))
        self.rec.log("world/robot/path", rr.Points3D([p], radii=0.0008, colors=[[90, 140, 255]]))
        self.rec.log("ctrl/yaw/applied", rr.Scalars([state.yaw_rate_rad_s]))

    def sim_truth(self, seq: int, capture_ns: int, truth: SimCameraFrame) -> None:
        if not self.enabled:
            return
        f = self.finger_id
        self._at(seq, capture_ns)
        self.rec.log(f"{f}/s/truth", rr.Scalars([truth.contact_s if truth.contact_s is not None
                                                 else float("nan")]))
        self.rec.log("sim/normal_force_n", rr.Scalars([truth.normal_force_n]))
        if self._pose is not None and truth.in_contact and truth.contact_s is not None:
            p, q = self._pose
            point = p + quat_to_matrix(q) @ np.array([truth.contact_s * FINGER_LENGTH_M, 0.0, 0.0])
            self.rec.log("world/sim/contact", rr.Points3D([point], radii=0.003, colors=[[0, 220, 120]]))
            # Stems hang along base Z: draw the touched stem through its contact point.
            half = np.array([0.0, 0.0, 0.05])
            self.rec.log("world/sim/stem", rr.LineStrips3D(
                [[point - half, point + half]], radii=0.0015, colors=[[40, 160, 60]]))
        else:
            self.rec.log("world/sim/contact", rr.Clear(recursive=False))

    def scalar(self, path: str, value: float) -> None:
        if self.enabled:
            self.rec.log(path, rr.Scalars([value]))

    def event(self, text: str, level: str = "INFO", seq: int | None = None,
              capture_ns: int | None = None) -> None:
        if not self.enabled:
            return
        if seq is not None and capture_ns is not None:
            self._at(seq, capture_ns)
        self.rec.log("events", rr.TextLog(text, level=level))

    def close(self) -> None:
        if self.enabled:
            self.rec.flush(timeout_sec=5.0)
            self.rec.disconnect()
            self.enabled = False
