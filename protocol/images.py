"""Image payload helpers: numpy arrays <-> frame bytes.

``bgr8`` is raw HxWx3 uint8 in OpenCV's channel order; ``jpeg`` goes through
OpenCV, imported lazily so that the protocol package itself needs only numpy.
Decoding failures raise :class:`protocol.DecodeError` like any other bad input.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from protocol.codec import DecodeError
from protocol.messages import SimCameraFrame, TactileFrame

Image = npt.NDArray[np.uint8]


def _cv2() -> Any:
    try:
        import cv2
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise RuntimeError(
            "JPEG needs OpenCV: pip install opencv-python-headless (the 'edge' extra)"
        ) from exc
    return cv2


def bgr8_to_bytes(image: npt.NDArray[Any]) -> bytes:
    """Raw bytes of an HxWx3 uint8 image."""
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected an HxWx3 uint8 image, got {image.dtype} {image.shape}")
    return np.ascontiguousarray(image).tobytes()


def bytes_to_bgr8(data: bytes, width: int, height: int) -> Image:
    """View raw bgr8 bytes as an HxWx3 array (read-only, no copy)."""
    if len(data) != width * height * 3:
        raise DecodeError(f"bgr8 data is {len(data)} bytes, expected {width * height * 3}")
    return np.frombuffer(data, dtype=np.uint8).reshape(height, width, 3)


def encode_jpeg(image: npt.NDArray[Any], quality: int = 90) -> bytes:
    if not 1 <= quality <= 100:
        raise ValueError(f"JPEG quality must be in 1..100, got {quality}")
    ok, buf = _cv2().imencode(".jpg", image, [_cv2().IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("OpenCV could not encode the image as JPEG")
    return bytes(buf.tobytes())


def decode_jpeg(data: bytes) -> Image:
    cv2 = _cv2()
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise DecodeError("JPEG data could not be decoded")
    return np.asarray(image, dtype=np.uint8)


def encode_image(image: npt.NDArray[Any], encoding: str, quality: int = 90) -> bytes:
    if encoding == "bgr8":
        return bgr8_to_bytes(image)
    if encoding == "jpeg":
        return encode_jpeg(image, quality)
    raise ValueError(f"unknown encoding {encoding!r}")


def decode_image(encoding: str, width: int, height: int, data: bytes) -> Image:
    """Pixels of a frame payload; a JPEG whose size differs from the header is an error."""
    if encoding == "bgr8":
        return bytes_to_bgr8(data, width, height)
    if encoding == "jpeg":
        image = decode_jpeg(data)
        if image.shape[:2] != (height, width):
            raise DecodeError(
                f"JPEG is {image.shape[1]}x{image.shape[0]}, header says {width}x{height}"
            )
        return image
    raise DecodeError(f"unknown encoding {encoding!r}")


def frame_image(frame: TactileFrame | SimCameraFrame) -> Image:
    """The pixels of a TactileFrame or SimCameraFrame as HxWx3 BGR uint8."""
    return decode_image(frame.encoding, frame.width, frame.height, frame.data)
