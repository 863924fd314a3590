"""No training command reads the simulator's ground truth (issue 19): the dataset cache every
training path loads hides it, and each of tfm, clm and drift trains the same on data whose
truth is poisoned or removed as on the intact data; a path that did read it fails."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from workstation.data.dataset import FrameCache, GroundTruthHidden
from workstation.data.episode import RecordWriter, list_episodes, read_episode
from workstation.data.synthetic import write_dataset
from workstation.learning.drift import DriftTrainConfig, train_drift
from workstation.learning.train import TrainConfig, train
from workstation.models.clm import CLM, CLMConfig
from workstation.models.folder import save_model_folder
from workstation.models.scaling import PoseScaler
from workstation.models.tfm import TFM, TFMConfig

SMALL_TFM = {"enc_channels": [8, 16], "dec_channels": 8}
SMALL_CLM = {"conv_channels": [4, 4], "hidden": [8, 4]}


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _poison(root: Path, how: str) -> Path:
    """A copy of ``root`` whose truth.rec is garbage (``poison``) or gone (``remove``)."""
    out = root.with_name(root.name + "-" + how)
    shutil.copytree(root, out, ignore=shutil.ignore_patterns(".cache-*"))
    rng = np.random.default_rng(7)
    for f in list_episodes(out):
        truth = read_episode(f).truth
        (f / "truth.rec").unlink()
        if how == "poison":
            w = RecordWriter(f / "truth.rec")
            for t in truth:
                t = {k: v for k, v in t.items() if k != "i"}
                w.append({**t, "in_contact": bool(rng.random() < 0.5), "contact_s": float(rng.uniform(-5, 5)),
                          "normal_force_n": float(rng.uniform(0, 99))})
            w.close()
    return out


@pytest.fixture(scope="module")
def sets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("truth")
    # Pushes carry no rig labels; a calibration set does.
    pushes = write_dataset(root / "pushes", episodes=4, frames=24, seed=1, labels=False)
    val = write_dataset(root / "val", episodes=2, frames=24, seed=2, labels=False)
    calib = write_dataset(root / "calib", episodes=3, frames=24, seed=3)
    sets = {"pushes": pushes, "val": val, "calib": calib}
    for name in list(sets):
        for how in ("poison", "remove"):
            sets[f"{name}-{how}"] = _poison(sets[name], how)
    return sets


def test_the_training_cache_hides_the_truth(sets: dict[str, Path]) -> None:
    fc = FrameCache.build(sets["pushes"])
    with pytest.raises(GroundTruthHidden, match="training never reads"):
        _ = fc.s_true
    with pytest.raises(GroundTruthHidden):
        _ = fc.force
    assert np.isfinite(FrameCache.build(sets["pushes"], truth=True).s_true).any()  # evaluation may
    # The poisoned truth really is different: a path that read it would train on garbage.
    poisoned = FrameCache.build(sets["pushes-poison"], truth=True).s_true
    assert np.nanmax(np.abs(poisoned)) > 1.5


def _history(rec: dict[str, object]) -> list[tuple[float, float]]:
    return [(e["train_loss"], e["val_loss"]) for e in rec["history"]]  # type: ignore[attr-defined, index]


@pytest.mark.parametrize("how", ["poison", "remove"])
def test_tfm_trains_the_same_without_truth(sets: dict[str, Path], tmp_path: Path, how: str) -> None:
    cfg = TrainConfig(model="tfm", epochs=2, batch_size=2, lr=3e-3, stride=6, val_fraction=0.25,
                      contact_only=True, progress=False, threads=1)
    intact = train(sets["pushes"], tmp_path / "a", cfg, model_config=SMALL_TFM)
    without = train(sets[f"pushes-{how}"], tmp_path / "b", cfg, model_config=SMALL_TFM)
    assert _history(without) == _history(intact)
    assert without["history"][-1]["train_loss"] < without["history"][0]["train_loss"]


@pytest.mark.parametrize("how", ["poison", "remove"])
def test_clm_trains_on_rig_labels_the_same_without_truth(sets: dict[str, Path], tmp_path: Path,
                                                         how: str) -> None:
    cfg = TrainConfig(model="clm", epochs=4, batch_size=8, lr=1e-3, val_fraction=0.2, progress=False)
    intact = train(sets["calib"], tmp_path / "a", cfg, model_config=SMALL_CLM)
    without = train(sets[f"calib-{how}"], tmp_path / "b", cfg, model_config=SMALL_CLM)
    assert _history(without) == _history(intact)
    assert without["history"][-1]["val_loss"] < without["history"][0]["val_loss"]
    # Pushes carry no rig labels: the CLM refuses them rather than reach for the truth.
    with pytest.raises(ValueError, match="rig label"):
        train(sets["pushes"], tmp_path / "c", cfg, model_config=SMALL_CLM)


def _model(folder: Path) -> Path:
    torch.manual_seed(0)
    tfm = TFM(TFMConfig(context=2, horizon=3, enc_channels=(4, 8), dec_channels=4)).eval()
    clm = CLM(CLMConfig(conv_channels=(4, 4), hidden=(8, 4))).eval()
    scaler = PoseScaler.fit(np.array([[-0.1, -0.1, 0.2, -3.2, -0.6, -0.6], [0.1, 0.1, 0.4, 3.2, 0.6, 0.6]]))
    return save_model_folder(folder, tfm=tfm, clm=clm, scaler=scaler)


def test_drift_trains_on_clm_readings_and_slides_the_same_without_truth(sets: dict[str, Path],
                                                                        tmp_path: Path) -> None:
    cfg = DriftTrainConfig(steps=20, batch_size=8, lr=1e-3, threads=1)
    runs = {}
    for tag, suffix in (("intact", ""), ("poison", "-poison"), ("remove", "-remove")):
        runs[tag] = train_drift(sets["pushes" + suffix], sets["val" + suffix], _model(tmp_path / tag), cfg,
                                log=lambda m: None, calibration=sets["calib" + suffix])
    for tag in ("poison", "remove"):
        assert runs[tag]["first_loss"] == runs["intact"]["first_loss"]
        assert runs[tag]["final_loss"] == runs["intact"]["final_loss"]
    assert runs["intact"]["labels"] == "clm" and len(runs["intact"]["windows"]) == 2
    manifest = json.loads((tmp_path / "intact" / "model.json").read_text())
    assert manifest["meta"]["drift"]["labels"] == "clm"


def test_the_sim_truth_ablation_does_read_the_truth(sets: dict[str, Path], tmp_path: Path) -> None:
    """The one path that reads truth is named for it: poisoned truth changes it, removed truth stops it."""
    cfg = DriftTrainConfig(steps=5, batch_size=8, lr=1e-3, threads=1)
    intact = train_drift(sets["pushes"], sets["val"], _model(tmp_path / "a"), cfg, log=lambda m: None,
                         labels="sim-truth")
    poisoned = train_drift(sets["pushes-poison"], sets["val-poison"], _model(tmp_path / "b"), cfg,
                           log=lambda m: None, labels="sim-truth")
    assert intact["labels"] == "sim-truth" and poisoned["first_loss"] != intact["first_loss"]
    with pytest.raises(ValueError, match="no window in contact"):
        train_drift(sets["pushes-remove"], sets["val-remove"], _model(tmp_path / "c"), cfg,
                    log=lambda m: None, labels="sim-truth")


def test_training_commands_run_on_data_without_truth(sets: dict[str, Path], tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    """The command lines themselves (default sizes, a step or two) on truth-less data."""
    from workstation.cli import main

    out = tmp_path / "m"
    assert main(["train", "clm", "--data", str(sets["calib-remove"]), "--out", str(out), "--epochs", "1",
                 "--threads", "1", "--no-progress"]) == 0
    assert main(["train", "tfm", "--data", str(sets["pushes-remove"]), "--out", str(out), "--epochs", "1",
                 "--max-train-windows", "2", "--max-val-windows", "1", "--batch-size", "1", "--stride", "8",
                 "--val-fraction", "0.25", "--threads", "1", "--no-progress"]) == 0
    assert main(["train", "drift", "--data", str(sets["pushes-remove"]), "--val", str(sets["val-remove"]),
                 "--calibration", str(sets["calib-remove"]), "--out", str(out), "--steps", "2",
                 "--batch-size", "4", "--threads", "1", "--no-progress"]) == 0
    assert '"labels": "clm"' in capsys.readouterr().out


def test_the_drift_label_mask_picks_the_push_frames_the_clm_labels(
        sets: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`train drift --label-on-score/--label-top-fraction`: a stricter contact mask labels fewer
    push frames than the default one, the manifest and the log say how many, and bad values are
    refused before any work. (The synthetic pushes' scores: 0 at rest, 0.16 at the 10th
    percentile, 0.35-0.36 from the 25th up, so the default 0.03 labels every touching frame.)"""
    from workstation.cli import main
    from workstation.learning.drift import LabelMask

    cfg = DriftTrainConfig(steps=2, batch_size=4, lr=1e-3, threads=1)
    said: list[str] = []
    default = train_drift(sets["pushes"], sets["val"], _model(tmp_path / "d"), cfg, log=said.append)
    strict = train_drift(sets["pushes"], sets["val"], _model(tmp_path / "x"), cfg, log=lambda m: None,
                         mask=LabelMask(top_fraction=0.05, on_score=0.3))
    d, st = default["label_mask"], strict["label_mask"]
    assert d["push_frames"] == st["push_frames"] > 0
    assert 0 < st["push_frames_labelled"] < d["push_frames_labelled"]
    assert st["on_score"] == 0.3 and d["on_score"] is None
    assert any(f"{d['push_frames_labelled']} of {d['push_frames']} push frames labelled" in m for m in said)
    manifest = json.loads((tmp_path / "x" / "model.json").read_text())
    assert manifest["meta"]["drift"]["label_mask"]["on_score"] == 0.3
    with pytest.raises(ValueError, match="no window in contact"):
        train_drift(sets["pushes"], sets["val"], _model(tmp_path / "s"), cfg, log=lambda m: None,
                    mask=LabelMask(on_score=1e3))

    base = ["train", "drift", "--data", str(sets["pushes"]), "--val", str(sets["val"]), "--out",
            str(tmp_path / "never"), "--steps", "1"]
    for extra, said_err in ((["--label-top-fraction", "0"], "top_fraction must be in (0, 1]"),
                            (["--label-on-score", "-1"], "on_score must be > 0"),
                            (["--labels", "sim-truth", "--label-on-score", "0.01"], "need --labels clm")):
        assert main(base + extra) == 2
        assert said_err in capsys.readouterr().err
        assert not (tmp_path / "never").exists()
