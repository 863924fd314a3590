"""The model folders the project ships, by name, and the start-up choice between them.

``default`` is the full TFM with the CLM, the drift head and the gains; ``small-tfm`` the
smaller TFM (encoder 16, 32 and decoder 16 channels) with the same CLM and gains and no
drift head, so that d-FPC runs the thesis's chain at a fifth of the step on a CPU-only PC
(docs/fleet.md). ``run`` measures its step at start-up and takes ``small-tfm`` when the user
named no folder and the full TFM's step cannot keep up with the frame rate.
"""

from __future__ import annotations

import json
import logging
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
import torch

from workstation import cli as ws_cli
from workstation.control.config import ControllerConfig
from workstation.control.stack import ControlStack, Models, load_models, load_stack
from workstation.models import DEFAULT_MODEL_DIR, SHIPPED_MODELS, SMALL_TFM_DIR, model_folder
from workstation.models.folder import load_model_folder
from workstation.models.inference import EagerPredictor, ExportedPredictor

torch.set_num_threads(1)


def test_every_shipped_name_resolves_to_its_folder_and_a_path_wins(tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    assert SHIPPED_MODELS == {"default": DEFAULT_MODEL_DIR, "small-tfm": SMALL_TFM_DIR}
    for name, folder in SHIPPED_MODELS.items():
        assert model_folder(name) == folder and (folder / "model.json").is_file()
    assert model_folder("runs/mine") == Path("runs/mine")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "default").mkdir()  # a folder of that name here is that folder, not the shipped one
    assert model_folder("default") == Path("default")
    args = ws_cli.build_parser().parse_args(["run", "--model", "small-tfm"])
    assert args.model == SMALL_TFM_DIR
    assert ws_cli.build_parser().parse_args(["bench", "--model", "small-tfm"]).model == SMALL_TFM_DIR


def test_the_small_folder_is_the_defaults_clm_and_gains_with_a_smaller_tfm_and_no_drift_head() -> None:
    full, small = load_model_folder(DEFAULT_MODEL_DIR), load_model_folder(SMALL_TFM_DIR)
    assert (SMALL_TFM_DIR / "clm.pt").read_bytes() == (DEFAULT_MODEL_DIR / "clm.pt").read_bytes()
    assert small.drift is None and full.drift is not None
    assert small.tfm_config.enc_channels == (16, 32) and small.tfm_config.dec_channels == 16
    assert (small.tfm_config.context, small.tfm_config.horizon) == (full.tfm_config.context,
                                                                     full.tfm_config.horizon)
    n_small = sum(p.numel() for p in small.tfm.parameters())
    n_full = sum(p.numel() for p in full.tfm.parameters())
    assert n_full > 10 * n_small, (n_full, n_small)
    tables = [tomllib.loads((d / "controller.toml").read_text()) for d in (DEFAULT_MODEL_DIR, SMALL_TFM_DIR)]
    assert tables[0] == tables[1]  # the same gains and contact settings, key by key
    # The same renderer as the default's, so the sim's default camera is the same whichever runs.
    assert small.meta is not None and full.meta is not None
    assert small.meta["sim_renderer"] == full.meta["sim_renderer"]
    # Without a drift head, "auto" is the thesis's chain: the TFM's frames read by the CLM.
    stacks = {d: load_stack(load_models(d, "eager", 1), None, "dfpc")
              for d in (DEFAULT_MODEL_DIR, SMALL_TFM_DIR)}
    assert stacks[SMALL_TFM_DIR].controller.dfpc_s_hat == "tfm"
    assert stacks[SMALL_TFM_DIR].controller.dfpc_derivative == "time"
    assert "step" in stacks[SMALL_TFM_DIR].graphs()
    assert stacks[DEFAULT_MODEL_DIR].controller.dfpc_s_hat == "drift"


def test_the_shipped_drift_head_was_trained_on_rig_labels_only() -> None:
    """Issue 19: the shipped drift head was trained on the sim's true stem locations. The record
    ``train drift`` writes into the manifest says what its labels were and which windows it saw:
    the CLM's readings of the pushes and the calibration set's rig labels, never the truth; and
    every shipped folder is the membrane plant's."""
    meta = load_model_folder(DEFAULT_MODEL_DIR).meta
    assert meta is not None and meta["drift"]["labels"] == "clm"
    assert all("(clm)" in name or "(rig labels)" in name for name in meta["drift"]["windows"])
    for folder in SHIPPED_MODELS.values():
        folder_meta = load_model_folder(folder).meta
        assert folder_meta is not None and folder_meta["sim_renderer"] == "membrane"


def test_the_small_folder_records_its_scores_against_the_full_tfm_and_copy_last() -> None:
    """What docs/fleet.md reports, kept with the weights: scored once on the 16 episodes of
    evaluation seed 314383. On the membrane plant neither TFM improved on its start, the rounded
    mean of the context frames (docs/experiments.md), so the full TFM is no better than the
    small one there, only never worse."""
    meta = load_model_folder(SMALL_TFM_DIR).meta
    scores = json.loads((SMALL_TFM_DIR / "eval.json").read_text())
    assert meta is not None and scores["windows"] == 574 and scores["horizon"] == 10
    assert meta["eval"]["s_abs_diff_vs_full"] == scores["s_abs_diff"] <= 0.01  # issue 21's bound
    mae = scores["mae_vs_recorded"]
    assert meta["eval"]["mae_vs_recorded"]["small"] == mae["option"] < mae["copy_last"]
    assert mae["full"] <= mae["option"]
    assert meta["tfm"]["val_loss"] < meta["tfm"]["val_copy_last_l1"]  # what chose to score it


def test_the_small_tfm_on_the_fast_path_computes_what_it_does_eagerly(tmp_path: Path) -> None:
    bundle = load_model_folder(SMALL_TFM_DIR)
    eager = EagerPredictor(bundle, threads=1)
    fast = ExportedPredictor(bundle, "openvino", precision="f32", threads=1, cache_dir=tmp_path)
    rng = np.random.default_rng(7)
    base = rng.random((1, 3, 8, 8)).astype(np.float32)
    frames = np.clip(np.repeat(np.repeat(base, 8, 2), 8, 3) + 0.05 * rng.random((8, 3, 64, 64)), 0, 1)
    frames = frames.astype(np.float32)
    poses = rng.uniform(-1, 1, (18, 6)).astype(np.float32)
    reference = frames[:2].mean(axis=0)
    for i in range(3):
        want, got = eager.step(frames[i:i + 5], poses[i:i + 15], reference), fast.step(
            frames[i:i + 5], poses[i:i + 15], reference)
        assert np.abs(got.pred - want.pred).max() <= 1e-4
        assert np.abs(got.s_pred - want.s_pred).max() <= 1e-4


class _Costly:
    """A predictor whose every call costs ``cost_s`` of compute (a slow CPU), so that the
    start-up choice sees known speeds."""

    backend, precision = "eager", "f32"

    def __init__(self, cost_s: float) -> None:
        self.cost_s = cost_s

    def locate(self, frames: object, reference: object) -> list[float]:
        return [0.5]

    def step(self, frames: object, poses: object, reference: object) -> None:
        time.sleep(self.cost_s)  # stands for compute time, not a wait for an event


def _thesis_chain_stack(cost_s: float, path: Path) -> ControlStack:
    models = Models(predictor=_Costly(cost_s), scaler=None, has_drift=False, context=5, horizon=10,  # type: ignore[arg-type]
                    path=path)
    return ControlStack(ControllerConfig(kind="dfpc", dfpc_s_hat="tfm", dfpc_derivative="time"),
                        None, models, None)  # type: ignore[arg-type]


def test_start_up_takes_the_smaller_tfm_only_when_the_full_one_cannot_keep_up_and_none_was_named(
        caplog: pytest.LogCaptureFixture) -> None:
    from workstation.live.fleet import pick_for_frame_rate

    full, small = _thesis_chain_stack(0.06, DEFAULT_MODEL_DIR), _thesis_chain_stack(0.001, SMALL_TFM_DIR)
    asked: list[bool] = []

    def fallback() -> ControlStack:
        asked.append(True)
        return small

    with caplog.at_level(logging.INFO, logger="workstation.live.fleet"):
        assert pick_for_frame_rate(full, fallback, 1) is small
    assert asked and "picked the smaller TFM" in caplog.text and str(SMALL_TFM_DIR) in caplog.text
    caplog.clear()
    asked.clear()
    with caplog.at_level(logging.INFO, logger="workstation.live.fleet"):  # --model named: kept, warned
        assert pick_for_frame_rate(full, fallback, 1, may_switch=False) is full
    assert not asked and "cannot keep up with the frame rate" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="workstation.live.fleet"):  # it fits: nothing else is tried
        assert pick_for_frame_rate(full, fallback, 1, frame_period_s=10.0) is full
    assert not asked and "cannot keep up" not in caplog.text
    caplog.clear()
    slower = _thesis_chain_stack(0.12, SMALL_TFM_DIR)
    with caplog.at_level(logging.INFO, logger="workstation.live.fleet"):  # the other is no faster: kept
        assert pick_for_frame_rate(full, lambda: slower, 1) is full
        assert pick_for_frame_rate(full, lambda: None, 1) is full
    assert caplog.text.count("no smaller TFM is faster") == 2


def test_run_starts_the_thesis_chain_on_the_smaller_tfm_when_the_full_one_is_too_slow(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    """The real folders through ``run``'s start-up, on this machine's real step times. No frame
    period fits either step here (it is set to 1 us), so the choice is the faster one: the
    smaller TFM, 11.7x fewer FLOPs a step. An explicit ``--model default`` is kept."""
    from workstation.commands import run as run_cmd
    from workstation.live import fleet

    monkeypatch.setattr(fleet, "FRAME_PERIOD_S", 1e-6)
    config = tmp_path / "thesis.toml"
    config.write_text('[controller]\ndfpc_s_hat = "tfm"\n')
    parse = ws_cli.build_parser().parse_args
    with caplog.at_level(logging.INFO):
        built = run_cmd._stack(parse(["run", "--controller", "dfpc", "--config", str(config),
                                      "--threads", "1"]))
    assert not isinstance(built, int)
    stack, loop = built
    assert stack.models is not None and stack.models.path == SMALL_TFM_DIR
    assert stack.controller.dfpc_s_hat == "tfm" and loop.controller_config.kind == "dfpc"
    assert "picked the smaller TFM" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.INFO):
        kept = run_cmd._stack(parse(["run", "--controller", "dfpc", "--config", str(config), "--threads", "1",
                                     "--model", "default"]))
    assert not isinstance(kept, int) and kept[0].models is not None
    assert kept[0].models.path == DEFAULT_MODEL_DIR and "cannot keep up" in caplog.text
