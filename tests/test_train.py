"""Training: a few steps reduce the loss; checkpoints, resume and the records it writes."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import torch

from workstation.data.synthetic import write_dataset
from workstation.learning.train import TrainConfig, train
from workstation.models.folder import load_clm, load_tfm

SMALL_TFM = {"enc_channels": [8, 16], "dec_channels": 8}  # same structure, a fraction of the compute


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("train-data"), episodes=4, frames=24)


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def test_a_few_steps_reduce_the_loss_and_write_the_folder(data: Path, tmp_path: Path) -> None:
    out = tmp_path / "model"
    cfg = TrainConfig(model="tfm", epochs=3, batch_size=2, lr=3e-3, stride=3, val_fraction=0.25,
                      progress=False, threads=1)
    rec = train(data, out, cfg, model_config=SMALL_TFM)
    losses = [e["train_loss"] for e in rec["history"]]
    assert losses[-1] < losses[0]
    assert rec["history"][-1]["val_loss"] < rec["history"][0]["val_loss"]
    tfm, scaler = load_tfm(out)  # loads on its own, fp16 weights back as fp32
    assert tfm.config.enc_channels == (8, 16) and scaler.dim == 6
    doc = json.loads((out / "training.json").read_text())["tfm"]
    for key in ("data_seed", "code_commit", "epochs", "wall_s", "seconds_per_epoch", "final", "split",
                "val_copy_last_l1"):
        assert key in doc
    assert doc["epochs"] == 3 and set(doc["split"]["train"]).isdisjoint(doc["split"]["val"])
    assert (out / "loss_curve_tfm.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_resume_continues_the_history(data: Path, tmp_path: Path) -> None:
    out = tmp_path / "model"
    base = dict(model="tfm", batch_size=2, lr=1e-3, stride=6, val_fraction=0.25, progress=False)
    first = train(data, out, TrainConfig(epochs=1, **base), model_config=SMALL_TFM)  # type: ignore[arg-type]
    resumed = train(data, out, TrainConfig(epochs=2, **base), resume=True,  # type: ignore[arg-type]
                    model_config=SMALL_TFM)
    assert [e["epoch"] for e in resumed["history"]] == [1, 2]
    assert resumed["history"][0] == first["history"][0]


def test_clm_learns_the_location(data: Path, tmp_path: Path) -> None:
    out = tmp_path / "model"
    cfg = TrainConfig(model="clm", epochs=6, batch_size=8, lr=1e-3, val_fraction=0.2, progress=False)
    rec = train(data, out, cfg)
    hist = rec["history"]
    assert hist[-1]["val_loss"] < hist[0]["val_loss"]
    load_clm(out)


def test_warm_up_trains_a_short_rollout_and_keeps_the_full_horizon(data: Path, tmp_path: Path) -> None:
    out = tmp_path / "model"
    cfg = TrainConfig(model="tfm", epochs=2, batch_size=2, lr=3e-3, stride=6, val_fraction=0.25,
                      warmup_epochs=1, warmup_horizon=1, progress=False)
    rec = train(data, out, cfg, model_config=SMALL_TFM)
    h = rec["history"]
    # Validation always scores the full horizon; the warm-up epoch's steps are the cheaper ones.
    assert h[1]["val_loss"] < h[0]["val_loss"] or h[0]["epoch_s"] < h[1]["epoch_s"]
    tfm, _ = load_tfm(out)
    assert tfm.config.horizon == 10


def test_bad_config_is_refused() -> None:
    with pytest.raises(ValueError, match="lr"):
        TrainConfig(model="tfm", lr=-1.0)
    with pytest.raises(ValueError, match="model"):
        TrainConfig(model="gan")
    with pytest.raises(ValueError, match="output"):
        TrainConfig(model="tfm", output="sigmoid")


def test_init_from_a_thesis_model_into_the_warp_output(data: Path, tmp_path: Path) -> None:
    """Fine-tuning (recipe step 2): every weight but the output conv carries over; the warp model
    starts as copy-last; the run records where it started; a mismatched folder is refused."""
    output = "warp"
    src = tmp_path / "thesis"
    base: dict[str, Any] = dict(model="tfm", batch_size=2, stride=6, val_fraction=0.25, progress=False)
    train(data, src, TrainConfig(epochs=1, lr=1e-3, **base), model_config=SMALL_TFM)
    thesis, _ = load_tfm(src)
    out = tmp_path / "warp"
    rec = train(data, out, TrainConfig(epochs=1, lr=1e-9, output=output, init_from=str(src),
                                       **base), model_config=SMALL_TFM)
    assert rec["init_from"]["folder"] == str(src) and len(rec["init_from"]["digest"]) == 64
    tuned, _ = load_tfm(out)
    assert tuned.config.output == output and thesis.config.output == "thesis"
    tuned_state = tuned.state_dict()
    assert all(k.startswith("warp.") for k in set(tuned_state) - set(thesis.state_dict()))
    for name, a in thesis.state_dict().items():
        b = tuned_state[name]
        if name.startswith("skip."):
            assert float(b.abs().max()) < 1e-6, name  # zero change, up to the 1e-9 learning rate
            continue
        assert torch.allclose(a, b, atol=1e-3), name  # fp16 storage of (nearly) the same weights
    frames = torch.rand(1, tuned.config.window, 3, 64, 64)
    with torch.no_grad():
        pred = tuned(frames, torch.zeros(1, tuned.config.window, 6))
    last = frames[:, tuned.config.context - 1:tuned.config.context]
    assert torch.allclose(pred, last.expand_as(pred), atol=1e-4)
    with pytest.raises(ValueError, match="does not match"):
        other = TrainConfig(epochs=1, output="warp", init_from=str(src), **base)
        train(data, tmp_path / "other", other, model_config={"dec_channels": 4, "enc_channels": [8, 16]})
    with pytest.raises(ValueError, match="init-from"):
        train(data, tmp_path / "none", TrainConfig(epochs=1, init_from=str(tmp_path / "missing"), **base),
              model_config=SMALL_TFM)


@pytest.mark.parametrize("output", ["warp", "denoise"])
def test_a_stage_that_training_only_makes_worse_keeps_its_start(data: Path, tmp_path: Path,
                                                                 output: str) -> None:
    """The warp and denoise stages start as a baseline (copy-last, the rounded context mean); the
    start is scored as epoch 0, and a run whose epochs are all worse ships the start."""
    out = tmp_path / output
    base = dict(model="tfm", batch_size=2, stride=6, val_fraction=0.25, progress=False, output=output)
    rec = train(data, out, TrainConfig(epochs=2, lr=0.5, **base), model_config=SMALL_TFM)  # type: ignore[arg-type]
    history = json.loads((out / "training.json").read_text())["tfm"]
    start = history["val_l1_at_start"]
    assert all(e["val_loss"] > start for e in history["history"]), "lr 0.5 should only make it worse"
    assert rec["best_epoch"] == 0 and rec["best_val_loss"] == pytest.approx(start)
    tfm, _ = load_tfm(out)
    with torch.no_grad():
        assert float(tfm.warp.weight.abs().max()) == 0.0  # the saved model is the untouched start


def test_a_denoise_stage_from_a_warp_folder_holds_its_image_channels_at_zero(data: Path,
                                                                          tmp_path: Path) -> None:
    """Fine-tuned from a warp model, the denoise stage keeps every weight but the skip conv's
    image channels, which it holds at zero (they may have been trained in the warp model)."""
    from workstation.learning.train import init_from_folder
    from workstation.models.folder import save_model_folder
    from workstation.models.scaling import PoseScaler
    from workstation.models.tfm import TFM, TFMConfig

    cfg = TFMConfig(enc_channels=(8, 16), dec_channels=8, output="warp")
    warp = TFM(cfg)
    with torch.no_grad():
        torch.nn.init.normal_(warp.skip.weight, std=0.05)
    save_model_folder(tmp_path / "warp", tfm=warp, scaler=PoseScaler((-1.0,) * 6, (1.0,) * 6))
    den = TFM(TFMConfig(enc_channels=(8, 16), dec_channels=8, output="denoise"))
    init_from_folder(den, tmp_path / "warp")
    assert float(den.skip.weight.detach()[:, 3:].abs().max()) == 0.0
    assert torch.equal(den.skip.weight[:, :3], warp.skip.weight[:, :3])
    assert torch.equal(den.enc1.weight, warp.enc1.weight)


def test_a_smaller_tfm_from_the_command_line_and_its_distance_from_another(
        data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``train tfm --enc-channels/--dec-channels`` builds the smaller TFM option, and
    ``eval --against`` scores it against another folder's TFM on the same windows."""
    from workstation.cli import main

    # the thesis output: a warp stage that one epoch made worse keeps its copy-last start, and
    # two copy-last folders would have nothing between them to measure
    common = ["--data", str(data), "--epochs", "1", "--batch-size", "2", "--stride", "6",
              "--val-fraction", "0.25", "--threads", "1", "--no-progress", "--output", "thesis"]
    full, small = tmp_path / "full", tmp_path / "small"
    assert main(["train", "tfm", "--out", str(full), "--enc-channels", "8,16", "--dec-channels", "8",
                 *common]) == 0
    assert main(["train", "clm", "--data", str(data), "--out", str(full), "--epochs", "1",
                 "--threads", "1", "--no-progress"]) == 0
    assert main(["train", "tfm", "--out", str(small), "--enc-channels", "4,8", "--dec-channels", "4",
                 *common]) == 0
    tfm, _ = load_tfm(small)
    assert tfm.config.enc_channels == (4, 8) and tfm.config.dec_channels == 4
    capsys.readouterr()
    report = tmp_path / "against.json"
    assert main(["eval", "--model", str(small), "--against", str(full), "--data", str(data),
                 "--stride", "6", "--threads", "1", "--no-progress", "--json", str(report)]) == 0
    r = json.loads(report.read_text())
    assert r["windows"] > 0 and len(r["s_abs_diff_per_step"]) == r["horizon"]
    assert 0.0 <= r["s_abs_diff"] <= r["s_abs_diff_max"] <= 1.0 and r["image_mae"] > 0.0
    assert set(r["mae_vs_recorded"]) == {"option", "full", "copy_last"} and r["copy_last_s_abs_diff"] >= 0.0
    # A folder against itself: the same rollouts, the same s.
    assert main(["eval", "--model", str(full), "--against", str(full), "--data", str(data),
                 "--stride", "6", "--threads", "1", "--no-progress", "--json", str(report)]) == 0
    same = json.loads(report.read_text())
    assert same["s_abs_diff"] == 0.0 and same["image_mae"] == 0.0
    assert main(["train", "clm", "--data", str(data), "--out", str(tmp_path / "c"), "--enc-channels", "4,8",
                 "--threads", "1", "--no-progress"]) == 2  # a TFM option, refused for the CLM
