"""Issue 16 finding 8: the ONNX export cache runs only graphs exported from the bundle's weights.

A foreign ``clm.onnx`` at the cache path (another model's, with or without its binding) was
used as it was; now each cached graph carries the sha256 of the weights it was exported from
and of itself, and is exported again when either differs. Real exports, real onnxruntime.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from workstation.models.clm import CLMConfig
from workstation.models.folder import ModelBundle, random_bundle
from workstation.models.inference import (
    EagerPredictor,
    ExportedPredictor,
    binding_path,
    export_graph,
)
from workstation.models.tfm import TFMConfig

torch.set_num_threads(1)
TCFG = TFMConfig(context=3, horizon=4, image_size=32, enc_channels=(16, 32), dec_channels=16, output="thesis")


def small(seed: int) -> ModelBundle:
    return random_bundle(seed=seed, tfm_config=TCFG, clm_config=CLMConfig(image_size=32))


@pytest.fixture(scope="module")
def bundles() -> tuple[ModelBundle, ModelBundle]:
    return small(21), small(22)


def inputs() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(5)
    return rng.random((4, 3, 32, 32)).astype(np.float32), rng.random((3, 32, 32)).astype(np.float32)


def locate(bundle: ModelBundle, cache: Path) -> np.ndarray:
    frames, reference = inputs()
    predictor = ExportedPredictor(bundle, "onnxruntime", threads=1, cache_dir=cache)
    return np.asarray(predictor.locate(frames, reference))


BINDINGS = {  # what lies beside the foreign clm.onnx -> what the warning must say
    "ours": "the file changed since it was exported",
    "theirs": "exported from other weights",
    "none": "no binding to the weights",  # e.g. a cache written before bindings existed
}


@pytest.mark.parametrize("binding", list(BINDINGS))
def test_a_foreign_graph_in_the_cache_is_not_run_but_exported_again(
        bundles: tuple[ModelBundle, ModelBundle], tmp_path: Path, binding: str,
        caplog: pytest.LogCaptureFixture) -> None:
    ours, theirs = bundles
    assert ours.digest != theirs.digest
    foreign = export_graph(theirs, "clm", tmp_path / "theirs")
    path = export_graph(ours, "clm", tmp_path / "ours")
    frames, reference = inputs()
    want = np.asarray(EagerPredictor(ours).locate(frames, reference))
    other = locate(theirs, tmp_path / "theirs")
    assert np.abs(want - other).max() > 1e-3  # the two models tell apart on this input
    shutil.copyfile(foreign, path)  # another model's clm.onnx at our cache path
    if binding == "theirs":
        shutil.copyfile(binding_path(foreign), binding_path(path))
    elif binding == "none":
        binding_path(path).unlink()
    caplog.set_level(logging.WARNING, logger="workstation.models.inference")
    got = locate(ours, tmp_path / "ours")
    np.testing.assert_allclose(got, want, atol=1e-4)
    assert any(BINDINGS[binding] in r.getMessage() for r in caplog.records)
    assert path.read_bytes() != foreign.read_bytes()  # exported again, from our weights


def test_a_cached_graph_edited_after_export_is_exported_again(
        bundles: tuple[ModelBundle, ModelBundle], tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    ours, _ = bundles
    path = export_graph(ours, "clm", tmp_path)
    good = path.read_bytes()
    path.write_bytes(good[:-1] + bytes([good[-1] ^ 1]))  # one bit of the graph flipped
    caplog.set_level(logging.WARNING, logger="workstation.models.inference")
    assert export_graph(ours, "clm", tmp_path) == path
    assert "the file changed since it was exported" in caplog.text
    assert path.read_bytes() != good[:-1] + bytes([good[-1] ^ 1])


def test_a_bound_graph_is_reused_without_exporting(bundles: tuple[ModelBundle, ModelBundle],
                                                   tmp_path: Path) -> None:
    ours, _ = bundles
    path = export_graph(ours, "clm", tmp_path)
    stamp = path.stat().st_mtime_ns
    assert export_graph(ours, "clm", tmp_path) == path and path.stat().st_mtime_ns == stamp


# --- two processes filling one cache (found running two experiment queues at once) ---------
# The second process's OpenVINO compile_model failed with "filesystem error: cannot set
# permissions ... .blob" while the first was writing the same blob; export and compile now
# hold an flock on the cache folder. The race itself seldom shows with a model this small: the
# first test checks that both processes go through the locked path and agree, the second that
# the lock excludes another process.

CHILD = """
import sys
from pathlib import Path
import numpy as np
from tests.test_inference_cache import inputs, small
from workstation.models.inference import ExportedPredictor

frames, reference = inputs()
predictor = ExportedPredictor(small(21), "openvino", precision="f32", threads=1, cache_dir=Path(sys.argv[1]))
np.save(sys.argv[2], np.asarray(predictor.locate(frames, reference)))
"""


def test_two_processes_fill_one_cache_at_once(tmp_path: Path) -> None:
    pytest.importorskip("openvino")
    import subprocess
    import sys

    cache = tmp_path / "cache"
    root = Path(__file__).resolve().parents[1]
    procs = [subprocess.Popen([sys.executable, "-c", CHILD, str(cache), str(tmp_path / f"out{i}.npy")],
                              cwd=root, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for i in range(2)]
    outs = [p.communicate(timeout=300)[0] for p in procs]
    for p, out in zip(procs, outs, strict=True):
        assert p.returncode == 0, out[-3000:]
    a, b = (np.load(tmp_path / f"out{i}.npy") for i in range(2))
    np.testing.assert_array_equal(a, b)
    assert list(cache.rglob("*.blob")), "OpenVINO wrote no compiled blob to the cache"
    locks = {p.parent.name for p in cache.rglob(".lock")}
    assert "openvino" in locks and len(locks) == 2, f"export and compile must both lock: {locks}"


def test_the_cache_lock_excludes_another_process(tmp_path: Path) -> None:
    import fcntl
    import subprocess
    import sys

    from workstation.models.inference import cache_lock

    # The holder keeps the lock until its stdin closes: no sleep to outlast.
    holder = ("import sys\nfrom pathlib import Path\n"
              "from workstation.models.inference import cache_lock\n"
              "with cache_lock(Path(sys.argv[1])):\n    print('held', flush=True)\n    sys.stdin.read()\n")
    root = Path(__file__).resolve().parents[1]
    p = subprocess.Popen([sys.executable, "-c", holder, str(tmp_path)], cwd=root, stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout is not None and p.stdout.readline().strip() == "held"
        with (tmp_path / ".lock").open("a") as f, pytest.raises(BlockingIOError):
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    finally:
        assert p.stdin is not None
        p.stdin.close()  # the holder lets go and exits
        p.wait(timeout=60)
    with cache_lock(tmp_path):  # the holder is gone: the lock is free again
        pass
