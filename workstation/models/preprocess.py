"""Camera image -> model input, the one transform that training and the live controller share.

The finger's camera sees a half-cone membrane in the middle of a wider frame; the
models see a 64x64 RGB square of it. Using the same function on both sides is what
keeps a trained model valid live: any change here invalidates shipped weights.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

MODEL_IMAGE_SIZE = 64  # side of the square model image, pixels (thesis 3.2.4: 64x64 was chosen)


def to_model_image(bgr: npt.NDArray[Any], size: int = MODEL_IMAGE_SIZE) -> npt.NDArray[np.float32]:
    """HxWx3 uint8 BGR -> (3, size, size) float32 RGB in [0, 1].

    Centre crop to a square (the membrane sits in the middle of the frame), resize with
    INTER_AREA (averages pixels when shrinking, so markers do not alias), BGR -> RGB.
    """
    if not isinstance(bgr, np.ndarray):
        raise TypeError(f"expected a numpy image, got {type(bgr).__name__}")
    if bgr.dtype != np.uint8 or bgr.ndim != 3 or bgr.shape[2] != 3:
        raise ValueError(f"expected an HxWx3 uint8 BGR image, got {bgr.dtype} {bgr.shape}")
    h, w = bgr.shape[:2]
    if h == 0 or w == 0:
        raise ValueError(f"empty image {bgr.shape}")
    side = min(h, w)
    top, left = (h - side) // 2, (w - side) // 2
    square = bgr[top:top + side, left:left + side]
    interpolation = cv2.INTER_AREA if side >= size else cv2.INTER_LINEAR
    small = cv2.resize(square, (size, size), interpolation=interpolation)  # (size, size, 3) BGR
    rgb = small[:, :, ::-1]  # (H, W, 3) RGB
    chw = np.ascontiguousarray(rgb.transpose(2, 0, 1))  # (3, H, W)
    return chw.astype(np.float32) * np.float32(1.0 / 255.0)
