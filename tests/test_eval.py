"""Metrics on hand-computed cases, SSIM against scikit-image, and eval end to end."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from skimage.metrics import structural_similarity

from workstation.data.dataset import FrameCache
from workstation.data.synthetic import write_dataset
from workstation.learning.evaluate import evaluate
from workstation.learning.metrics import (
    THESIS_PSNR_OFFSET_DB,
    mae_per_image,
    mse_per_image,
    psnr_per_image,
    ssim_per_image,
)
from workstation.models.clm import CLM
from workstation.models.folder import save_model_folder
from workstation.models.scaling import PoseScaler
from workstation.models.tfm import TFM, TFMConfig

SSIM_TOL = 1e-9  # ours vs scikit-image on the same images (both float64)


def test_constant_images_by_hand() -> None:
    pred = np.full((1, 3, 16, 16), 0.5)
    target = np.full((1, 3, 16, 16), 0.6)
    assert mae_per_image(pred, target)[0] == pytest.approx(0.1)
    assert mse_per_image(pred, target)[0] == pytest.approx(0.01)
    assert psnr_per_image(pred, target)[0] == pytest.approx(20.0)  # 10 log10(255^2 / 25.5^2)
    # Flat images: the structure term is C2/C2 = 1, only the luminance term is left.
    c1 = (0.01 * 255) ** 2
    m1, m2 = 0.5 * 255, 0.6 * 255
    assert ssim_per_image(pred, target)[0] == pytest.approx((2 * m1 * m2 + c1) / (m1**2 + m2**2 + c1))
    assert ssim_per_image(target, target)[0] == pytest.approx(1.0)
    assert THESIS_PSNR_OFFSET_DB == pytest.approx(48.1308, abs=1e-4)


def test_ssim_matches_scikit_image() -> None:
    rng = np.random.default_rng(1)
    a = rng.random((5, 3, 64, 64))
    b = np.clip(a + rng.normal(0.0, 0.15, a.shape), 0.0, 1.0)
    b[0] = a[0] * 0.5  # a dimmed copy
    ours = ssim_per_image(a, b)
    for i in range(len(a)):
        ref = structural_similarity(a[i].transpose(1, 2, 0) * 255.0, b[i].transpose(1, 2, 0) * 255.0,
                                    gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                    data_range=255, channel_axis=2)
        assert abs(ours[i] - ref) < SSIM_TOL


def test_shape_errors_are_clear() -> None:
    with pytest.raises(ValueError, match="differ in shape"):
        mae_per_image(np.zeros((1, 3, 8, 8)), np.zeros((1, 3, 8, 9)))
    with pytest.raises(ValueError, match="smaller than"):
        ssim_per_image(np.zeros((1, 3, 8, 8)), np.zeros((1, 3, 8, 8)))


@pytest.fixture
def zero_model(tmp_path: Path) -> Path:
    """All weights zero: the thesis-output TFM predicts (tanh(0) + 1) / 2 = 0.5 everywhere, the
    CLM sigmoid(0) = 0.5."""
    tfm, clm = TFM(TFMConfig(output="thesis")), CLM()
    for m in (tfm, clm):
        with torch.no_grad():
            for p in m.parameters():
                p.zero_()
    scaler = PoseScaler((-1.0,) * 6, (1.0,) * 6)
    return save_model_folder(tmp_path / "zero", tfm=tfm, clm=clm, scaler=scaler)


def test_eval_on_a_tiny_dataset_by_hand(tmp_path: Path, zero_model: Path) -> None:
    torch.set_num_threads(1)
    data = write_dataset(tmp_path / "data", episodes=2, frames=17)
    res = evaluate(zero_model, data, stride=1, batch_size=4, progress=False)
    fc = FrameCache.build(data, truth=True)
    # By hand: windows of 15 in episodes of 17 frames start at 0, 1, 2.
    targets, lasts, contexts = [], [], []
    for e in fc.episodes:
        for k in range(3):
            w = fc.frames[e.start + k:e.start + k + 15].astype(np.float64) / 255.0
            targets.append(w[5:])
            lasts.append(np.repeat(w[4:5], 10, axis=0))
            contexts.append(w[:5])
    t = np.stack(targets)  # (6, 10, 3, 64, 64)
    assert res["frames"] == 6 * 10 and res["horizon"] == 10
    assert res["mae"] == pytest.approx(np.abs(0.5 - t).mean(), rel=1e-6)
    assert res["mse"] == pytest.approx(((0.5 - t) ** 2).mean(), rel=1e-6)
    assert res["mae_last"] == pytest.approx(np.abs(0.5 - t[:, -1]).mean(), rel=1e-6)
    psnr = -10 * np.log10(((0.5 - t) ** 2).mean(axis=(2, 3, 4)))
    assert res["psnr"] == pytest.approx(psnr.mean(), rel=1e-6)
    base = res["baseline_copy_last"]
    last = np.stack(lasts)
    assert base["mae"] == pytest.approx(np.abs(last - t).mean(), rel=1e-6)
    assert base["per_step"][0]["mae"] == pytest.approx(np.abs(last[:, 0] - t[:, 0]).mean(), rel=1e-6)
    assert [p["k"] for p in res["per_step"]] == list(range(1, 11))
    mean = np.round(np.stack(contexts).mean(axis=1, keepdims=True) * 255) / 255  # (6, 1, 3, 64, 64)
    assert res["baseline_context_mean"]["mae"] == pytest.approx(np.abs(mean - t).mean(), rel=1e-5)
    assert set(res) == {"frames", "horizon", "mae", "mse", "psnr", "ssim", "mae_last", "mse_last",
                        "psnr_last", "ssim_last", "per_step", "baseline_copy_last", "baseline_context_mean",
                        "clm_location_mae"}
    # CLM outputs 0.5: its error is the mean distance of the true s from the middle.
    s = fc.s_true[np.isfinite(fc.s_true)]
    assert res["clm_location_mae"] == pytest.approx(np.abs(0.5 - s).mean(), rel=1e-5)
    json.dumps(res)  # plain JSON (no NaN)
    assert math.isfinite(res["ssim"]) and 0.0 < res["ssim"] <= 1.0
