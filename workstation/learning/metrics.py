"""Image-prediction metrics: MAE, MSE, PSNR and SSIM, per image.

Inputs are float arrays in [0, 1] shaped ``(..., 3, H, W)``. MAE and MSE are on
[0, 1]. PSNR is the usual definition on a 255 peak with the image on [0, 255],
``10 log10(255^2 / MSE_255) = -10 log10(MSE_01)``, per image and then averaged
(the thesis put a 255 peak over MSE on [0, 1]: its figures read 48.13 dB higher).
An exact match is capped at :data:`PSNR_CAP_DB`. SSIM follows thesis appendix
C.2: images on [0, 255], an 11x11 Gaussian window with sigma 1.5, C1 = (0.01
*255)^2, C2 = (0.03*255)^2, only the "valid" part of the map (5 pixels cropped
at each side), averaged over the map and then over the channels.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F

Array = npt.NDArray[np.floating]

PSNR_CAP_DB = 100.0  # an exact match (MSE 0) would be +inf
THESIS_PSNR_OFFSET_DB = 20.0 * math.log10(255.0)  # 48.13: their 255 peak on [0, 1] images
SSIM_WINDOW = 11
SSIM_SIGMA = 1.5


def _check(pred: Array, target: Array) -> None:
    if pred.shape != target.shape:
        raise ValueError(f"prediction {pred.shape} and target {target.shape} differ in shape")
    if pred.ndim < 3 or pred.shape[-3] not in (1, 3):
        raise ValueError(f"expected (..., C, H, W) images with C in (1, 3), got {pred.shape}")


def mae_per_image(pred: Array, target: Array) -> Array:
    _check(pred, target)
    return np.abs(pred.astype(np.float64) - target).mean(axis=(-3, -2, -1))


def mse_per_image(pred: Array, target: Array) -> Array:
    _check(pred, target)
    return ((pred.astype(np.float64) - target) ** 2).mean(axis=(-3, -2, -1))


def psnr_per_image(pred: Array, target: Array) -> Array:
    mse = mse_per_image(pred, target)
    floor = 10.0 ** (-PSNR_CAP_DB / 10.0)
    return -10.0 * np.log10(np.maximum(mse, floor))


def _gaussian_window() -> torch.Tensor:
    # Same taps as cv2.getGaussianKernel(11, 1.5) (the thesis's window).
    x = torch.arange(SSIM_WINDOW, dtype=torch.float64) - (SSIM_WINDOW - 1) / 2
    g = torch.exp(-(x**2) / (2 * SSIM_SIGMA**2))
    g = g / g.sum()
    return torch.outer(g, g)  # (11, 11)


def ssim_per_image(pred: Array, target: Array, batch: int = 2048) -> Array:
    """SSIM of each image pair, thesis appendix C.2 (valid window, per-channel mean)."""
    _check(pred, target)
    lead = pred.shape[:-3]
    c, h, w = pred.shape[-3:]
    if h < SSIM_WINDOW or w < SSIM_WINDOW:
        raise ValueError(f"images of {h}x{w} are smaller than the {SSIM_WINDOW}x{SSIM_WINDOW} window")
    a_all = torch.from_numpy(np.ascontiguousarray(pred, dtype=np.float64).reshape(-1, c, h, w))
    b_all = torch.from_numpy(np.ascontiguousarray(target, dtype=np.float64).reshape(-1, c, h, w))
    window = _gaussian_window().expand(c, 1, SSIM_WINDOW, SSIM_WINDOW).contiguous()
    c1 = (0.01 * 255) ** 2
    c2 = (0.03 * 255) ** 2
    out = []
    for i in range(0, a_all.shape[0], batch):
        a = a_all[i:i + batch] * 255.0  # (N, C, H, W) on [0, 255]
        b = b_all[i:i + batch] * 255.0

        def blur(x: torch.Tensor) -> torch.Tensor:
            return F.conv2d(x, window, groups=c)  # valid: (N, C, H-10, W-10)

        mu1, mu2 = blur(a), blur(b)
        s11 = blur(a * a) - mu1 * mu1
        s22 = blur(b * b) - mu2 * mu2
        s12 = blur(a * b) - mu1 * mu2
        num = (2 * mu1 * mu2 + c1) * (2 * s12 + c2)
        den = (mu1 * mu1 + mu2 * mu2 + c1) * (s11 + s22 + c2)
        out.append((num / den).mean(dim=(-2, -1)).mean(dim=-1))  # (N,)
    return torch.cat(out).numpy().reshape(lead)


METRICS = ("mae", "mse", "psnr", "ssim")


def image_metrics(pred: Array, target: Array) -> dict[str, Array]:
    """Every metric per image, arrays shaped like the leading dimensions."""
    return {"mae": mae_per_image(pred, target), "mse": mse_per_image(pred, target),
            "psnr": psnr_per_image(pred, target), "ssim": ssim_per_image(pred, target)}
