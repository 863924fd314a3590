"""TFM / CLM shapes and behaviour, a tiny overfit, pose scaling, preprocessing, model folders."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from workstation.models.clm import CLM, CLMConfig
from workstation.models.folder import (
    ModelFolderError,
    load_clm,
    load_model_folder,
    load_tfm,
    random_bundle,
    save_model_folder,
)
from workstation.models.preprocess import to_model_image
from workstation.models.scaling import PoseScaler, ScalerError
from workstation.models.tfm import TFM, TFMConfig

torch.set_num_threads(1)

# A scaled-down TFM (same code, fewer channels, smaller images) keeps training tests fast.
# The thesis output stage: untrained, the warp one copies the last frame whatever the poses.
TINY = TFMConfig(context=2, horizon=3, image_size=16, enc_channels=(8, 16), dec_channels=8, output="thesis")


def test_tfm_shapes_and_range() -> None:
    tfm = TFM().eval()
    frames = torch.rand(2, 5, 3, 64, 64)
    poses = torch.rand(2, 15, 6) * 2 - 1
    with torch.no_grad():
        out = tfm(frames, poses)
        assert tfm.encode(frames[:, 0] * 2 - 1).shape == (2, 128, 16, 16)
    assert out.shape == (2, 10, 3, 64, 64)
    assert float(out.min()) >= 0.0 and float(out.max()) <= 1.0


def test_tfm_rejects_bad_shapes() -> None:
    tfm = TFM(TINY)
    with pytest.raises(ValueError, match="frames must be"):
        tfm(torch.rand(1, 2, 3, 8, 8), torch.rand(1, 5, 6))
    with pytest.raises(ValueError, match="poses must be"):
        tfm(torch.rand(1, 2, 3, 16, 16), torch.rand(1, 4, 6))
    with pytest.raises(ValueError, match="teacher forcing needs >= 4"):
        tfm(torch.rand(1, 2, 3, 16, 16), torch.rand(1, 5, 6), teacher_forcing=True)


def test_tfm_autoregressive_ignores_future_frames_but_teacher_forcing_uses_them() -> None:
    torch.manual_seed(0)
    tfm = TFM(TINY).eval()
    frames = torch.rand(1, 5, 3, 16, 16)
    poses = torch.rand(1, 5, 6)
    changed = frames.clone()
    changed[:, 2:] = torch.rand(1, 3, 3, 16, 16)  # frames after the context
    with torch.no_grad():
        free_a, free_b = tfm(frames, poses), tfm(changed, poses)
        tf_a, tf_b = tfm(frames, poses, teacher_forcing=True), tfm(changed, poses, teacher_forcing=True)
    torch.testing.assert_close(free_a, free_b, rtol=0, atol=0)
    # The first prediction comes from the last context frame either way; later ones differ.
    torch.testing.assert_close(tf_a[:, 0], free_a[:, 0])
    assert float((tf_a[:, 1:] - tf_b[:, 1:]).abs().max()) > 1e-4


def test_tfm_is_causal_in_the_planned_poses() -> None:
    torch.manual_seed(1)
    tfm = TFM(TINY).eval()
    frames = torch.rand(1, 2, 3, 16, 16)
    poses = torch.rand(1, 5, 6)
    later = poses.clone()
    later[:, 4] += 1.0  # the last planned pose only conditions the last prediction
    with torch.no_grad():
        a, b = tfm(frames, poses), tfm(frames, later)
    torch.testing.assert_close(a[:, :2], b[:, :2], rtol=0, atol=0)
    assert float((a[:, 2] - b[:, 2]).abs().max()) > 1e-6


def test_denoise_output_starts_as_the_rounded_context_mean() -> None:
    """The denoise stage warps the context mean and emits frames on the 8-bit grid; untrained,
    every predicted frame is the context mean rounded to the grid, and gradients still flow."""
    cfg = TFMConfig(context=3, horizon=4, image_size=16, enc_channels=(8, 16), dec_channels=8,
                    output="denoise")
    tfm = TFM(cfg)
    frames = torch.rand(2, 7, 3, 16, 16)
    with torch.no_grad():
        pred = tfm(frames, torch.rand(2, 7, 6))
    mean = frames[:, :3].mean(dim=1, keepdim=True)
    want = torch.round(mean * 255) / 255
    assert torch.allclose(pred, want.expand_as(pred), atol=1e-6)
    assert not torch.allclose(pred[:, 0], frames[:, 2], atol=1e-3)  # not copy-last
    torch.nn.init.normal_(tfm.warp.weight, std=0.05)
    loss = (tfm(frames, torch.rand(2, 7, 6)) - frames[:, 3:]).abs().mean()
    loss.backward()
    assert tfm.warp.weight.grad is not None and float(tfm.warp.weight.grad.abs().sum()) > 0


def test_warp_output_starts_as_copy_last_and_stays_in_range() -> None:
    """The warp stage (the shipped model's, the default) predicts the change to the current
    frame; untrained, no change."""
    assert TFMConfig().output == "warp"
    cfg = TFMConfig(context=2, horizon=3, image_size=16, enc_channels=(8, 16), dec_channels=8)
    tfm = TFM(cfg).eval()
    frames = torch.rand(2, 5, 3, 16, 16)
    with torch.no_grad():
        pred = tfm(frames, torch.rand(2, 5, 6))
        assert torch.equal(pred, frames[:, 1:2].expand_as(pred))  # the last context frame, exactly
        assert tfm.skip.bias is not None
        tfm.skip.bias.fill_(5.0)  # a change far out of range is clipped to the image range
        assert float(tfm(frames, torch.rand(2, 5, 6)).min()) == 1.0
    with pytest.raises(ValueError, match="output"):
        TFMConfig(output="residual")  # removed: no shipped model used it
    legacy = {k: v for k, v in TFMConfig().to_dict().items() if k != "output"}
    assert TFMConfig.from_dict(legacy).output == "thesis"  # folders written before the option
    assert TFMConfig.from_dict({**TFMConfig().to_dict(), "output_levels": 0}) == TFMConfig()
    with pytest.raises(ValueError, match="output_levels"):
        TFMConfig.from_dict({**TFMConfig().to_dict(), "output_levels": 255})


def test_clm_shapes_and_range() -> None:
    clm = CLM().eval()
    with torch.no_grad():
        s = clm(torch.rand(7, 3, 64, 64) * 2 - 1)
    assert s.shape == (7,)
    assert bool(((s >= 0) & (s <= 1)).all())
    with pytest.raises(ValueError, match="diff must be"):
        clm(torch.rand(7, 3, 32, 32))


def _moving_blob_clip(n: int, size: int, shift: int) -> torch.Tensor:
    """A bright disc sliding across a dark membrane: (n, 3, size, size) in [0, 1]."""
    yy, xx = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    frames = []
    for t in range(n):
        cx = 3 + shift * t
        disc = (((xx - cx) ** 2 + (yy - size / 2) ** 2) < 9).float()
        frames.append(torch.stack([disc, 0.5 * disc, 0.2 + 0.0 * disc]))
    return torch.stack(frames)


def _fit(model: torch.nn.Module, loss_fn: Callable[[], torch.Tensor], lr: float,
         max_steps: int) -> list[float]:
    """Adam on ``loss_fn`` until the loss falls 20x or ``max_steps``; the loss of every step."""
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    losses: list[float] = []
    for _ in range(max_steps):
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        if losses[-1] < losses[0] / 20:
            break
    return losses


def test_tfm_overfits_a_handful_of_frames() -> None:
    torch.manual_seed(0)
    tfm = TFM(TINY)
    window = TINY.window
    clips = torch.stack([_moving_blob_clip(window, 16, s) for s in (2, 1)])  # (2, 5, 3, H, W)
    poses = torch.linspace(-1, 1, window)[None, :, None].expand(2, window, 6).clone()
    poses[1] *= 0.5
    target = clips[:, TINY.context:]
    losses = _fit(tfm, lambda: torch.nn.functional.mse_loss(tfm(clips, poses, teacher_forcing=True),
                                                            target), lr=3e-3, max_steps=300)
    assert losses[-1] < losses[0] / 10, (losses[0], losses[-1])


def test_clm_overfits_locations() -> None:
    torch.manual_seed(0)
    cfg = CLMConfig(image_size=16, conv_channels=(4, 8), hidden=(16, 8))
    clm = CLM(cfg)
    clip = _moving_blob_clip(6, 16, 2)
    diff = clip - clip[:1] * 0
    s_true = torch.linspace(0.1, 0.9, 6)
    losses = _fit(clm, lambda: torch.nn.functional.mse_loss(clm(diff), s_true), lr=1e-2,
                  max_steps=400)
    assert losses[-1] < losses[0] / 10, (losses[0], losses[-1])


# --- pose scaling -------------------------------------------------------------------------


def test_pose_scaler_fit_transform_roundtrip() -> None:
    rng = np.random.default_rng(0)
    poses = rng.normal(size=(50, 6)) * [0.1, 0.2, 0.05, 0.3, 0.1, 0.1]
    poses[:, 4] = 0.25  # a component that never moved
    sc = PoseScaler.fit(poses)
    scaled = sc.transform(poses)
    assert scaled.dtype == np.float32 and scaled.shape == (50, 6)
    np.testing.assert_allclose(scaled[:, [0, 1, 2, 3, 5]].min(axis=0), -1, atol=1e-6)
    np.testing.assert_allclose(scaled[:, [0, 1, 2, 3, 5]].max(axis=0), 1, atol=1e-6)
    np.testing.assert_allclose(scaled[:, 4], -1)
    np.testing.assert_allclose(sc.inverse_transform(scaled), poses, atol=1e-6)
    again = PoseScaler.from_json(sc.to_json())
    assert again == sc


@pytest.mark.parametrize("text, match", [
    ("not json", "not valid JSON"),
    ("[1, 2]", "must be an object"),
    ('{"format": 9, "kind": "minmax"}', "unsupported"),
    ('{"format": 1, "kind": "minmax", "data_min": [0], "data_max": [1, 2], "feature_range": [0, 1]}',
     "differ in length"),
    ('{"format": 1, "kind": "minmax", "data_min": [1], "data_max": [0], "feature_range": [0, 1]}',
     "below data_min"),
    ('{"format": 1, "kind": "minmax", "data_min": ["a"], "data_max": [0], "feature_range": [0, 1]}',
     "must be numbers"),
])
def test_pose_scaler_rejects_bad_json(text: str, match: str) -> None:
    with pytest.raises(ScalerError, match=match):
        PoseScaler.from_json(text)


def test_pose_scaler_rejects_bad_arrays() -> None:
    sc = PoseScaler((0.0,) * 6, (1.0,) * 6)
    with pytest.raises(ScalerError, match="expected"):
        sc.transform(np.zeros((3, 5)))
    with pytest.raises(ScalerError, match="NaN"):
        PoseScaler.fit(np.full((3, 6), np.nan))


# --- preprocessing ------------------------------------------------------------------------


def test_to_model_image_crops_centre_resizes_and_swaps_to_rgb() -> None:
    img = np.zeros((120, 160, 3), np.uint8)
    img[:, :20] = (255, 255, 255)  # outside the centre square: cropped away
    img[:, 20:140, 2] = 255  # BGR red inside the square
    out = to_model_image(img)
    assert out.shape == (3, 64, 64) and out.dtype == np.float32
    np.testing.assert_allclose(out[0], 1.0)  # red is channel 0 in RGB
    np.testing.assert_allclose(out[1:], 0.0)


@pytest.mark.parametrize("bad", [np.zeros((10, 10), np.uint8), np.zeros((10, 10, 3), np.float32),
                                 np.zeros((0, 10, 3), np.uint8)])
def test_to_model_image_rejects_bad_input(bad: np.ndarray) -> None:
    with pytest.raises(ValueError):
        to_model_image(bad)


# --- model folders ------------------------------------------------------------------------


def _outputs(tfm: TFM, clm: CLM) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(3)
    frames = torch.rand(1, 5, 3, 64, 64, generator=g)
    poses = torch.rand(1, 15, 6, generator=g)
    with torch.no_grad():
        return tfm(frames, poses), clm(frames[0] - frames[0, :1])


@pytest.mark.parametrize("half", [False, True])
def test_model_folder_roundtrip(tmp_path: Path, half: bool) -> None:
    b = random_bundle(seed=5)
    save_model_folder(tmp_path, b.tfm, b.clm, b.scaler, half=half, meta={"trained_on": "nothing"})
    loaded = load_model_folder(tmp_path)
    assert loaded.tfm_config == b.tfm_config and loaded.clm_config == b.clm_config
    assert loaded.scaler == b.scaler and loaded.meta == {"trained_on": "nothing"}
    assert all(p.dtype == torch.float32 for p in loaded.tfm.parameters())
    assert len(loaded.digest) == 64
    (ref_p, ref_s), (got_p, got_s) = _outputs(b.tfm, b.clm), _outputs(loaded.tfm, loaded.clm)
    tol = 2e-3 if half else 0.0
    torch.testing.assert_close(got_p, ref_p, rtol=0, atol=tol)
    torch.testing.assert_close(got_s, ref_s, rtol=0, atol=tol)
    payload = torch.load(tmp_path / "tfm.pt", weights_only=True)
    assert payload["dtype"] == ("float16" if half else "float32")
    assert set(payload) >= {"config", "state_dict"}


def test_model_folder_half_is_smaller(tmp_path: Path) -> None:
    b = random_bundle()
    save_model_folder(tmp_path / "f32", b.tfm, b.clm, b.scaler)
    save_model_folder(tmp_path / "f16", b.tfm, b.clm, b.scaler, half=True)
    assert (tmp_path / "f16/tfm.pt").stat().st_size < 0.6 * (tmp_path / "f32/tfm.pt").stat().st_size


def test_model_folder_parts_saved_separately(tmp_path: Path) -> None:
    b = random_bundle()
    save_model_folder(tmp_path, tfm=b.tfm, scaler=b.scaler)
    _, scaler = load_tfm(tmp_path)
    assert scaler == b.scaler
    with pytest.raises(ModelFolderError, match=r"missing clm\.pt"):
        load_model_folder(tmp_path)
    save_model_folder(tmp_path, clm=b.clm)
    assert load_model_folder(tmp_path).digest
    with pytest.raises(ModelFolderError, match="needs its PoseScaler"):
        save_model_folder(tmp_path / "other", tfm=b.tfm)


@pytest.mark.parametrize("missing", ["tfm.pt", "clm.pt", "scalers.json"])
def test_model_folder_missing_file(tmp_path: Path, missing: str) -> None:
    b = random_bundle()
    save_model_folder(tmp_path, b.tfm, b.clm, b.scaler)
    (tmp_path / missing).unlink()
    with pytest.raises(ModelFolderError, match=f"missing {missing}"):
        load_model_folder(tmp_path)


def test_model_folder_refuses_mixed_files(tmp_path: Path) -> None:
    a, b = random_bundle(seed=1), random_bundle(seed=2)
    save_model_folder(tmp_path / "a", a.tfm, a.clm, a.scaler)
    save_model_folder(tmp_path / "b", b.tfm, b.clm, b.scaler)
    shutil.copy(tmp_path / "b/clm.pt", tmp_path / "a/clm.pt")
    with pytest.raises(ModelFolderError, match=r"clm\.pt: does not match model\.json"):
        load_model_folder(tmp_path / "a")


def test_model_folder_refuses_wrong_kind_and_misfit_weights(tmp_path: Path) -> None:
    b = random_bundle()
    save_model_folder(tmp_path, b.tfm, b.clm, b.scaler)
    shutil.copy(tmp_path / "clm.pt", tmp_path / "tfm.pt")
    _resign(tmp_path)
    with pytest.raises(ModelFolderError, match="expected tfm weights, found 'clm'"):
        load_model_folder(tmp_path)
    payload = torch.load(tmp_path / "clm.pt", weights_only=True)
    payload["config"]["hidden"] = [64, 32]
    torch.save(payload, tmp_path / "clm.pt")
    save_model_folder(tmp_path, tfm=b.tfm)
    with pytest.raises(ModelFolderError, match="weights do not fit the saved config"):
        load_model_folder(tmp_path)


def test_model_folder_refuses_scaler_of_wrong_size(tmp_path: Path) -> None:
    b = random_bundle()
    save_model_folder(tmp_path, b.tfm, b.clm, b.scaler)
    (tmp_path / "scalers.json").write_text(PoseScaler((0.0,) * 3, (1.0,) * 3).to_json())
    _resign(tmp_path)
    with pytest.raises(ModelFolderError, match="3 components"):
        load_model_folder(tmp_path)


def test_model_folder_refuses_garbage(tmp_path: Path) -> None:
    with pytest.raises(ModelFolderError, match="not found"):
        load_model_folder(tmp_path / "nope")
    with pytest.raises(ModelFolderError, match="not a model folder"):
        load_model_folder(tmp_path)
    b = random_bundle()
    save_model_folder(tmp_path, b.tfm, b.clm, b.scaler)
    (tmp_path / "clm.pt").write_bytes(b"\x80\x04 definitely not a checkpoint")
    _resign(tmp_path)
    with pytest.raises(ModelFolderError, match="cannot load weights"):
        load_clm(tmp_path)
    (tmp_path / "model.json").write_text("{")
    with pytest.raises(ModelFolderError, match="not valid JSON"):
        load_model_folder(tmp_path)


def _resign(d: Path) -> None:
    """Re-hash the files as they are now: the checks after the hash must catch what remains."""
    import hashlib
    manifest = json.loads((d / "model.json").read_text())
    for name in manifest["files"]:
        manifest["files"][name]["sha256"] = hashlib.sha256((d / name).read_bytes()).hexdigest()
    (d / "model.json").write_text(json.dumps(manifest))
