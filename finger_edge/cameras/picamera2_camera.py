"""CSI cameras through libcamera's picamera2 (CSI cameras do not work through V4L2 capture).

picamera2 comes from the OS package ``python3-picamera2`` (the agent's venv is made
with ``--system-site-packages``), so it is imported only when this source connects.

The frame duration is pinned with ``FrameDurationLimits`` so the sensor runs at
exactly ``fps``; ``exposure_us``/``analogue_gain`` switch auto exposure off so the
LED's brightness never makes the exposure hunt. Each request carries
``SensorTimestamp`` (start of exposure of the first line, ns; libcamera documents
CLOCK_BOOTTIME, which equals CLOCK_MONOTONIC on a Pi that never suspends) and, on
recent libcamera, ``FrameWallClock`` (the same instant on CLOCK_REALTIME, ns).
"""

from __future__ import annotations

from typing import Any

from finger_edge.cameras.base import Camera, CameraError, RawFrame

INSTALL_HINT = ("picamera2 is not installed: on Raspberry Pi OS run 'sudo apt install python3-picamera2' "
                "and create the agent's venv with --system-site-packages")


def import_picamera2() -> Any:
    try:
        from picamera2 import Picamera2
    except ImportError as exc:
        raise CameraError(f"{INSTALL_HINT} ({exc})") from None
    return Picamera2


def camera_controls(fps: float, exposure_us: int, analogue_gain: float) -> dict[str, Any]:
    """The libcamera controls for a fixed frame rate and, optionally, a fixed exposure."""
    frame_us = round(1e6 / fps)
    controls: dict[str, Any] = {"FrameDurationLimits": (frame_us, frame_us)}
    if exposure_us > 0:
        controls.update(AeEnable=False, ExposureTime=int(exposure_us))
        if analogue_gain > 0:
            controls["AnalogueGain"] = float(analogue_gain)
    elif analogue_gain > 0:
        controls["AnalogueGain"] = float(analogue_gain)
    return controls


class Picamera2Camera(Camera):
    name = "picamera2"

    def __init__(self, width: int = 640, height: int = 480, fps: float = 60.0, camera_index: int = 0,
                 exposure_us: int = 0, analogue_gain: float = 0.0) -> None:
        super().__init__(width, height, fps)
        self._index = camera_index
        self._controls = camera_controls(fps, exposure_us, analogue_gain)
        self._cam: Any = None
        self._model = "picamera2"

    @property
    def model(self) -> str:
        return self._model

    def _connect(self) -> None:
        picamera2 = import_picamera2()
        try:
            cam = picamera2(self._index)
        except (IndexError, RuntimeError) as exc:
            raise CameraError(f"no CSI camera {self._index} ({exc}): check the ribbon cable and the "
                              "dtoverlay in /boot/firmware/config.txt") from None
        self._model = str(cam.camera_properties.get("Model", "picamera2"))
        # picamera2's "RGB888" arrays are ordered B, G, R per pixel: OpenCV's BGR, no conversion.
        config = cam.create_video_configuration(
            main={"size": (self.width, self.height), "format": "RGB888"},
            controls=self._controls, buffer_count=4, queue=False)
        cam.configure(config)
        cam.start()
        self._cam = cam

    def _disconnect(self) -> None:
        if self._cam is not None:
            try:
                self._cam.stop()
            finally:
                self._cam.close()
                self._cam = None

    def _read(self, timeout_s: float) -> RawFrame | None:
        # Blocks for at most one frame period while the sensor runs; if the camera hangs it
        # blocks on, the capture loop's heartbeat stops and the systemd watchdog restarts us.
        request = self._cam.capture_request()
        try:
            image = request.make_array("main")[:, :, :3].copy()
            meta = request.get_metadata()
        finally:
            request.release()
        stamp = meta.get("SensorTimestamp")
        if stamp is None:
            raise CameraError("libcamera gave a frame without SensorTimestamp")
        wall = meta.get("FrameWallClock")
        return RawFrame(image, int(stamp), int(wall) if wall else None)
