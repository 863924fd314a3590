"""The exported fast path against the eager reference, on the same inputs and weights.

Tolerances (random weights, max abs difference, images in [0, 1], s in [0, 1]):
onnxruntime f32 and OpenVINO f32 1e-4 on images and s; OpenVINO at its default
precision (bf16 on an AMX CPU) 1e-2 on images and 5e-3 on s over the whole rollout.
docs/models.md gives what these come to on trained weights.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from workstation.models.clm import CLM, CLMConfig
from workstation.models.folder import ModelBundle, bundle_from_modules, random_bundle
from workstation.models.inference import (
    EagerPredictor,
    ExportedPredictor,
    InferenceError,
    export_onnx,
    make_predictor,
    padded_tfm,
)
from workstation.models.scaling import PoseScaler
from workstation.models.tfm import TFM, TFMConfig

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def bundle() -> ModelBundle:
    # The thesis output stage: random weights in every layer (an untrained warp stage copies the
    # last frame, which would make the comparisons below trivial).
    return random_bundle(seed=0, tfm_config=TFMConfig(output="thesis"))


@pytest.fixture(scope="module")
def small() -> ModelBundle:
    """The same code at a smaller size (fewer iterations and channels) exports in a fraction
    of the time: used for the predictor's logic, the full size for accuracy."""
    tcfg = TFMConfig(context=3, horizon=4, image_size=32, enc_channels=(16, 32), dec_channels=16,
                     output="thesis")
    return random_bundle(seed=1, tfm_config=tcfg, clm_config=CLMConfig(image_size=32))


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # One export per test session, shared with test_bench.py (same weights, same key).
    return tmp_path_factory.getbasetemp() / "tfm-onnx-cache"


@pytest.fixture(scope="module")
def inputs() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(4)
    # Smooth-ish images (what a membrane looks like) rather than white noise.
    base = rng.random((1, 3, 8, 8)).astype(np.float32)
    frames = np.repeat(np.repeat(base, 8, axis=2), 8, axis=3) + 0.05 * rng.random((12, 3, 64, 64))
    frames = np.clip(frames, 0, 1).astype(np.float32)
    poses = rng.uniform(-1, 1, (25, 6)).astype(np.float32)
    reference = frames[:3].mean(axis=0)
    return frames, poses, reference


@pytest.fixture(scope="module")
def eager(bundle: ModelBundle) -> EagerPredictor:
    return EagerPredictor(bundle, threads=1)


def _compare(fast: ExportedPredictor, eager: EagerPredictor, inputs: tuple[np.ndarray, ...],
             img_tol: float, s_tol: float) -> None:
    frames, poses, reference = inputs
    for i in range(3):  # consecutive windows: the encoding cache is exercised
        fr, po = frames[i:i + 5], poses[i:i + 15]
        ref_step, got = eager.step(fr, po, reference), fast.step(fr, po, reference)
        assert got.pred.shape == (10, 3, 64, 64) and got.s_pred.shape == (10,)
        assert np.abs(got.pred - ref_step.pred).max() <= img_tol
        assert np.abs(got.s_pred - ref_step.s_pred).max() <= s_tol
        assert abs(got.s_now - ref_step.s_now) <= s_tol
    assert fast.cache.hits == 2 * 4  # after the first step, c - 1 = 4 older frames came from the cache
    located = fast.locate(frames, reference)  # 12 frames: more than one static CLM batch
    assert located.shape == (12,)
    assert np.abs(located - eager.locate(frames, reference)).max() <= s_tol


def test_onnxruntime_matches_eager(bundle: ModelBundle, eager: EagerPredictor, cache_dir: Path,
                                   inputs: tuple[np.ndarray, ...]) -> None:
    fast = ExportedPredictor(bundle, "onnxruntime", threads=1, cache_dir=cache_dir)
    assert (fast.backend, fast.precision) == ("onnxruntime", "f32")
    _compare(fast, eager, inputs, img_tol=1e-4, s_tol=1e-4)


def test_openvino_f32_matches_eager(bundle: ModelBundle, eager: EagerPredictor, cache_dir: Path,
                                    inputs: tuple[np.ndarray, ...]) -> None:
    fast = ExportedPredictor(bundle, "openvino", precision="f32", threads=1, cache_dir=cache_dir)
    assert fast.precision == "f32"
    _compare(fast, eager, inputs, img_tol=1e-4, s_tol=1e-4)


def test_openvino_default_precision_matches_eager(bundle: ModelBundle, eager: EagerPredictor,
                                                  cache_dir: Path, inputs: tuple[np.ndarray, ...]) -> None:
    fast = make_predictor(bundle, "auto", threads=1, cache_dir=cache_dir)
    assert isinstance(fast, ExportedPredictor) and fast.backend == "openvino"
    assert fast.precision in ("bf16", "f32", "f16")
    _compare(fast, eager, inputs, img_tol=1e-2, s_tol=5e-3)


def _small_inputs() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(5)
    frames = rng.random((12, 3, 32, 32)).astype(np.float32)
    return frames, rng.uniform(-1, 1, (20, 6)).astype(np.float32), frames[:2].mean(axis=0)


@pytest.mark.parametrize("backend", ["onnxruntime", "openvino"])
def test_predict_matches_eager_and_cache_is_keyed_by_content(small: ModelBundle, cache_dir: Path,
                                                             backend: str) -> None:
    frames, poses, reference = _small_inputs()
    eager = EagerPredictor(small, threads=1)
    fast = ExportedPredictor(small, backend, precision="f32", threads=1, cache_dir=cache_dir)
    for i in range(3):
        got = fast.predict(frames[i:i + 3], poses[i:i + 7])
        assert got.shape == (4, 3, 32, 32)
        assert np.abs(got - eager.predict(frames[i:i + 3], poses[i:i + 7])).max() <= 1e-4
    assert (fast.cache.hits, fast.cache.misses) == (2 * 2, 2)
    changed = frames[3:6].copy()
    changed[0] = 1.0 - changed[0]  # an older context frame unlike any the predictor has seen
    got_step = fast.step(changed, poses[3:10], reference)
    want = eager.step(changed, poses[3:10], reference)
    assert np.abs(got_step.pred - want.pred).max() <= 1e-4
    assert np.abs(got_step.s_pred - want.s_pred).max() <= 1e-4
    assert fast.cache.misses == 2 + 1
    assert np.abs(fast.locate(frames[:1], reference) - eager.locate(frames[:1], reference)).max() <= 1e-4


def test_exports_are_cached_by_weights(small: ModelBundle, cache_dir: Path) -> None:
    first = export_onnx(small, cache_dir, graphs=["encoder"])["encoder"]
    stamp = first.stat().st_mtime_ns
    again = export_onnx(small, cache_dir, graphs=["encoder"])["encoder"]
    assert again == first and again.stat().st_mtime_ns == stamp
    other = random_bundle(seed=12, tfm_config=small.tfm_config, clm_config=small.clm_config)
    assert other.digest != small.digest
    other_path = export_onnx(other, cache_dir, graphs=["encoder"])["encoder"]
    assert other_path.parent != first.parent and small.digest[:20] in first.parent.name


def test_bad_inputs_and_backends_are_refused(bundle: ModelBundle, eager: EagerPredictor,
                                             inputs: tuple[np.ndarray, ...]) -> None:
    frames, poses, reference = inputs
    with pytest.raises(InferenceError, match="frames must be"):
        eager.predict(frames[:4], poses[:15])
    with pytest.raises(InferenceError, match="poses must be"):
        eager.predict(frames[:5], poses[:14])
    bad = poses[:15].copy()
    bad[3, 2] = np.nan
    with pytest.raises(InferenceError, match="NaN"):
        eager.predict(frames[:5], bad)
    with pytest.raises(InferenceError, match="reference must be"):
        eager.locate(frames, reference[:, :32])
    with pytest.raises(InferenceError, match="backend must be one of"):
        make_predictor(bundle, "tensorrt")
    with pytest.raises(InferenceError, match="precision must be one of"):
        make_predictor(bundle, "openvino", precision="int4")
    with pytest.raises(InferenceError, match="f32 only"):
        make_predictor(bundle, "eager", precision="bf16")


def test_exported_drift_head_matches_eager(small: ModelBundle, cache_dir: Path) -> None:
    """The drift head (what the shipped d-FPC reads) runs on the exported fast path too, keyed by
    its own weights: a retrained head is a new graph, the TFM's graphs stay cached."""
    from dataclasses import replace

    from workstation.models.drift import DriftConfig, DriftHead
    from workstation.models.inference import bundle_graphs, export_graph

    frames, _, reference = _small_inputs()
    torch.manual_seed(3)
    with_head = replace(small, drift=DriftHead(DriftConfig(context=3, horizon=4, image_size=32)).eval())
    assert "drift" in bundle_graphs(with_head) and "drift" not in bundle_graphs(small)
    want = EagerPredictor(with_head, threads=1).drift(frames[0:3], reference)
    fast = ExportedPredictor(with_head, "onnxruntime", threads=1, cache_dir=cache_dir)
    got = fast.drift(frames[0:3], reference)
    assert got.shape == (4,) and np.abs(got - want).max() <= 1e-5
    torch.manual_seed(4)
    other = replace(small, drift=DriftHead(DriftConfig(context=3, horizon=4, image_size=32)).eval())
    assert export_graph(other, "drift", cache_dir) != export_graph(with_head, "drift", cache_dir)
    assert export_graph(other, "encoder", cache_dir) == export_graph(with_head, "encoder", cache_dir)
    with pytest.raises(InferenceError, match="no drift head"):
        ExportedPredictor(small, "onnxruntime", threads=1, cache_dir=cache_dir).drift(frames[0:3], reference)


@pytest.mark.parametrize("output", ["thesis", "warp", "denoise"])
def test_exported_output_options_match_eager(cache_dir: Path, output: str) -> None:
    """Every output stage (models/tfm.py) exports and matches the reference."""
    cfg = TFMConfig(context=3, horizon=4, image_size=32, enc_channels=(16, 32), dec_channels=16,
                    output=output)
    torch.manual_seed(2)
    tfm = TFM(cfg)
    with torch.no_grad():  # leave the "copy last" start: some change and some warp to compute
        torch.nn.init.normal_(tfm.skip.weight, std=0.02)
        if output != "thesis":
            torch.nn.init.normal_(tfm.warp.weight, std=0.05)
    bundle = bundle_from_modules(tfm, CLM(CLMConfig(image_size=32)), PoseScaler((-1.0,) * 6, (1.0,) * 6))
    frames, poses, reference = _small_inputs()
    eager = EagerPredictor(bundle, threads=1)
    for backend in ("onnxruntime", "openvino"):
        fast = ExportedPredictor(bundle, backend, precision="f32", threads=1, cache_dir=cache_dir)
        for i in range(2):
            want, got = eager.step(frames[i:i + 3], poses[i:i + 7], reference), fast.step(
                frames[i:i + 3], poses[i:i + 7], reference)
            if output == "denoise":  # on the 8-bit grid: a float's last bit may round a pixel apart
                assert np.mean(np.abs(got.pred - want.pred) > 1e-4) < 1e-3, backend
                assert np.abs(got.pred - want.pred).max() <= 1 / 255 + 1e-4, backend
                assert np.abs(got.s_pred - want.s_pred).max() <= 1e-3, backend
                assert np.allclose(want.pred * 255, np.round(want.pred * 255), atol=1e-3)
            else:
                assert np.abs(got.pred - want.pred).max() <= 1e-4, backend
                assert np.abs(got.s_pred - want.s_pred).max() <= 1e-4, backend
            last = np.repeat(frames[i + 2][None], 4, axis=0)
            assert np.abs(want.pred - last).max() > 1e-3  # the output stage did something


def test_padded_tfm_computes_the_same_function(bundle: ModelBundle) -> None:
    """The export-time padding of the second ConvLSTM (140 -> 144 channels) changes nothing."""
    padded = padded_tfm(bundle.tfm)
    assert padded.lstm2.hidden_dim == 144 and bundle.tfm.lstm2.hidden_dim == 140
    assert padded_tfm(padded) is padded  # already a multiple of 16
    torch.manual_seed(3)
    frames, poses = torch.rand(2, 5, 3, 64, 64), torch.rand(2, 15, 6) * 2 - 1
    with torch.no_grad():
        assert torch.allclose(padded(frames, poses), bundle.tfm(frames, poses), atol=1e-6)


def test_sibling_shares_compiled_graphs_not_the_context_cache(small: ModelBundle, cache_dir: Path) -> None:
    frames, poses, reference = _small_inputs()
    first = ExportedPredictor(small, "onnxruntime", threads=1, cache_dir=cache_dir)
    first.step(frames[0:3], poses[0:7], reference)
    twin = first.sibling()
    assert twin._engines is first._engines and twin.cache is not first.cache
    got = twin.step(frames[4:7], poses[4:11], reference)
    want = EagerPredictor(small, threads=1).step(frames[4:7], poses[4:11], reference)
    assert np.abs(got.pred - want.pred).max() <= 1e-4
    assert (twin.cache.hits, twin.cache.misses) == (0, 2) and first.cache.misses == 2
