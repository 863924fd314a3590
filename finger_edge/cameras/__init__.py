"""Frame sources behind one interface (:class:`Camera`), chosen by name with :func:`make_camera`."""

from __future__ import annotations

import zenoh

from finger_edge.cameras.base import Camera, CameraError, EndOfStream, NotConnectedError, RawFrame
from finger_edge.config import CameraConfig

__all__ = ["Camera", "CameraError", "EndOfStream", "NotConnectedError", "RawFrame", "make_camera"]


def make_camera(config: CameraConfig, finger_id: str, session: zenoh.Session | None = None) -> Camera:
    """The source named by ``config.source`` (imports only what that source needs)."""
    if config.source == "synthetic":
        from finger_edge.cameras.synthetic import SyntheticCamera

        return SyntheticCamera(config.width, config.height, config.fps, config.seed, config.markers)
    if config.source == "picamera2":
        from finger_edge.cameras.picamera2_camera import Picamera2Camera

        return Picamera2Camera(config.width, config.height, config.fps, config.camera_index,
                               config.exposure_us, config.analogue_gain)
    if config.source == "opencv":
        from finger_edge.cameras.opencv_camera import OpenCVCamera

        return OpenCVCamera(config.device, config.width, config.height, config.fps, config.fourcc)
    if config.source == "replay":
        from finger_edge.cameras.replay import ReplayCamera

        return ReplayCamera(config.replay_path, config.width, config.height,
                            config.replay_fps or config.fps, config.replay_loop)
    if config.source == "sim":
        from finger_edge.cameras.sim import SimCamera

        if session is None:
            raise CameraError("the sim source needs a Zenoh session")
        return SimCamera(session, finger_id, config.width, config.height, config.fps,
                         config.sim_queue_frames)
    raise CameraError(f"unknown source {config.source!r}")
