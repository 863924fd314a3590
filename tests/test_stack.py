"""The control stack (workstation/control/stack.py): one way to build the controller from a model
folder and a config, for run, experiment and bench; the tuned gains a folder ships are the default."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest
import torch

from protocol.images import encode_jpeg
from protocol.messages import TactileFrame
from protocol.settings import ConfigError
from workstation.control.config import ControllerConfig, load_control_config
from workstation.control.loop import PredictionRequest
from workstation.control.stack import (
    ControlStep,
    DriftSHat,
    ModelMissing,
    TFMSHat,
    build_stack,
    load_models,
    load_stack,
)
from workstation.models import DEFAULT_MODEL_DIR
from workstation.models.clm import CLM, CLMConfig
from workstation.models.drift import DriftConfig, DriftHead
from workstation.models.folder import ModelFolderError, save_model_folder
from workstation.models.scaling import PoseScaler
from workstation.models.tfm import TFM, TFMConfig

TUNED = '[controller]\npd_kp = 2.5\ndfpc_kp = [0.3]\ndfpc_reference = "first-contact"\n' \
        '[contact]\non_score = 0.06\noff_score = 0.02\n'


def _folder(root: Path, drift: bool, gains: str | None = None) -> Path:
    torch.manual_seed(0)
    tfm = TFM(TFMConfig(context=2, horizon=3, enc_channels=(4, 8), dec_channels=4)).eval()
    clm = CLM(CLMConfig(conv_channels=(4, 4), hidden=(8, 4))).eval()
    scaler = PoseScaler(tuple([-1.0] * 6), tuple([1.0] * 6))
    head = DriftHead(DriftConfig(context=2, horizon=3)).eval() if drift else None
    return save_model_folder(root, tfm=tfm, clm=clm, scaler=scaler, drift=head, controller_toml=gains)


def _request() -> PredictionRequest:
    rng = np.random.default_rng(0)
    return PredictionRequest(rng.random((2, 3, 64, 64), dtype=np.float32), rng.uniform(-1, 1, (5, 6)),
                             np.zeros((3, 64, 64), np.float32), None, 1 / 60, 0, s_t=0.5)


def test_a_folder_with_a_drift_head_gives_d_fpc_the_drift_predictor(tmp_path: Path) -> None:
    models = load_models(_folder(tmp_path / "m", drift=True), "eager", threads=1)
    stack = build_stack(models, ControllerConfig(kind="dfpc"))
    assert (stack.controller.dfpc_s_hat, stack.controller.dfpc_derivative) == ("drift", "horizon")
    assert isinstance(stack.s_hat, DriftSHat)
    out = stack.s_hat(_request())
    assert out.s_hat.shape == (3,) and out.frames is None
    # Asked for the TFM explicitly, the same folder gives the TFM + CLM with the time derivative.
    tfm = build_stack(models, ControllerConfig(kind="dfpc", dfpc_s_hat="tfm"))
    assert isinstance(tfm.s_hat, TFMSHat) and tfm.controller.dfpc_derivative == "time"
    assert tfm.s_hat(_request()).frames is not None


def test_a_folder_without_one_gives_the_tfm_and_refuses_a_forced_drift_head(tmp_path: Path) -> None:
    models = load_models(_folder(tmp_path / "m", drift=False), "eager", threads=1)
    stack = build_stack(models, ControllerConfig(kind="dfpc"))
    assert (stack.controller.dfpc_s_hat, stack.controller.dfpc_derivative) == ("tfm", "time")
    assert isinstance(stack.s_hat, TFMSHat)
    with pytest.raises(ValueError, match="no drift head"):
        build_stack(models, ControllerConfig(kind="dfpc", dfpc_s_hat="drift"))


def test_auto_is_resolved_once_and_every_loop_shares_the_choice(tmp_path: Path) -> None:
    models = load_models(_folder(tmp_path / "m", drift=True), "eager", threads=1)
    stack = build_stack(models, ControllerConfig())
    assert "auto" not in (stack.controller.dfpc_s_hat, stack.controller.dfpc_derivative)
    first, second = stack.loop("dfpc"), stack.loop("dfpc")
    assert first.s_hat_predictor is stack.s_hat and second.s_hat_predictor is stack.s_hat
    assert first.controller_config.dfpc_derivative == "horizon"
    assert stack.loop("pd").s_hat_predictor is None and stack.loop("pd").locator is models.predictor
    assert stack.loop_config.context == 2 and stack.loop_config.horizon == 3
    with pytest.raises(ValueError, match="needs a model folder"):
        build_stack(None, ControllerConfig(kind="dfpc")).loop()


def test_the_folder_gains_are_the_default_and_a_config_overrides_them_key_by_key(tmp_path: Path) -> None:
    models = load_models(_folder(tmp_path / "m", drift=False, gains=TUNED), "eager", threads=1)
    stack = load_stack(models)
    assert stack.controller.pd_kp == 2.5 and stack.controller.dfpc_kp == (0.3,)
    assert stack.controller.dfpc_reference == "first-contact" and stack.contact.on_score == 0.06
    assert stack.controller.pd_kd == ControllerConfig().pd_kd  # not in the folder's file: the default
    user = tmp_path / "user.toml"
    user.write_text("[controller]\npd_kp = 4.0\n[contact]\non_frames = 4\n")
    over = load_stack(models, user, kind="pd")
    assert over.controller.kind == "pd" and over.controller.pd_kp == 4.0
    assert over.controller.dfpc_kp == (0.3,) and over.contact.on_score == 0.06 and over.contact.on_frames == 4
    user.write_text("[controller]\npd_kp = 'fast'\n")
    with pytest.raises(ConfigError, match="pd_kp"):
        load_stack(models, user)


def test_a_folder_whose_gains_were_edited_after_saving_is_refused(tmp_path: Path) -> None:
    folder = _folder(tmp_path / "m", drift=False, gains=TUNED)
    (folder / "controller.toml").write_text(TUNED.replace("2.5", "25.0"))
    with pytest.raises(ModelFolderError, match=r"controller\.toml"):
        load_stack(None, model_dir=folder)


def test_run_with_no_config_uses_the_shipped_tuned_gains() -> None:
    """``tfm-workstation run --controller dfpc``: the gains every reported table used, not the
    dataclass defaults, and the shipped drift head."""
    from workstation.cli import build_parser
    from workstation.commands.run import _stack

    args = build_parser().parse_args(["run", "--controller", "dfpc", "--backend", "eager", "--threads", "1"])
    built = _stack(args)
    assert not isinstance(built, int)
    stack, loop = built
    shipped = tomllib.loads((DEFAULT_MODEL_DIR / "controller.toml").read_text())
    for key, value in shipped["controller"].items():
        if key not in ("dfpc_s_hat", "dfpc_derivative"):
            got = getattr(stack.controller, key)
            assert (list(got) if isinstance(got, tuple) else got) == value, key
    for key, value in shipped["contact"].items():
        assert getattr(stack.contact, key) == value, key
    assert stack.controller.pd_kp != ControllerConfig().pd_kp  # the tuned gains differ from the defaults
    assert loop.controller_config == stack.controller and loop.controller.name == "dfpc"
    # The folder names its derivative ("time"); "auto" s_hat resolves to its drift head.
    assert isinstance(stack.s_hat, DriftSHat)
    assert stack.controller.dfpc_derivative == shipped["controller"]["dfpc_derivative"] == "time"
    # The same layering as `run --config`: the user's file over the folder's.
    assert load_control_config(None, "dfpc", base=DEFAULT_MODEL_DIR / "controller.toml")[0] == \
        as_written(stack.controller, shipped["controller"])


def as_written(resolved: ControllerConfig, table: dict[str, object]) -> ControllerConfig:
    """The resolved config with the s_hat source and derivative as the folder's file writes them
    ("auto" until a model folder resolves it)."""
    from dataclasses import replace

    return replace(resolved, dfpc_s_hat=str(table.get("dfpc_s_hat", "auto")),
                   dfpc_derivative=str(table.get("dfpc_derivative", "auto")))


def test_a_missing_folder_is_model_missing(tmp_path: Path) -> None:
    with pytest.raises(ModelMissing, match="no model folder"):
        load_models(tmp_path / "none")


def test_control_step_turns_a_frame_into_its_command(tmp_path: Path) -> None:
    """The single frame -> command path: JPEG bytes in, the command for that frame out."""
    models = load_models(_folder(tmp_path / "m", drift=True), "eager", threads=1)
    step = ControlStep(build_stack(models, ControllerConfig(kind="pd")).loop(), "panda0")
    image = np.full((120, 160, 3), 90, np.uint8)
    frame = TactileFrame("finger0", 7, 1_000, 5_000, 5_000, "jpeg", 160, 120, encode_jpeg(image, 90))
    answer = step(frame, capture_ns=5_000, now_ns=6_000, seq=3, stamp=lambda ms: 5_000 + int(ms * 1e6))
    cmd = answer.command
    assert (cmd.robot_id, cmd.seq, cmd.frame_seq, cmd.frame_capture_wall_ns) == ("panda0", 3, 7, 5_000)
    assert cmd.stamp_wall_ns == 5_000 + int(answer.compute_ms * 1e6)
    assert cmd.yaw_rate_rad_s == answer.result.yaw_rate_rad_s == 0.0  # no reference yet: no contact
    assert answer.frame.image.shape == (3, 64, 64) and answer.bgr.shape == (120, 160, 3)


def test_the_control_package_runs_without_importing_torch() -> None:
    """torch lives behind the inference seam: building the loop's code pulls none of it in."""
    import subprocess
    import sys

    code = ("import sys, workstation.control.stack, workstation.control.loop, workstation.live.runner; "
            "sys.exit(1 if 'torch' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code], timeout=120).returncode == 0


def test_the_graphs_warmed_up_before_the_first_frame_are_exactly_those_the_controller_runs(
        tmp_path: Path) -> None:
    """``run`` compiles ``stack.graphs()`` at start-up; a step must then compile nothing more
    (a lazy export at the first contact stalled d-FPC's first push for seconds)."""
    models = load_models(_folder(tmp_path / "m", drift=True), "auto", threads=1, cache_dir=tmp_path / "c")
    if models.backend == "eager":
        pytest.skip("no exported backend installed (openvino or onnxruntime)")
    engines = models.predictor._engines  # type: ignore[attr-defined]
    assert build_stack(models, ControllerConfig(kind="pd")).graphs() == ("clm",)
    for s_hat, expected in (("drift", ("clm", "drift")), ("tfm", ("clm", "encoder", "step"))):
        stack = build_stack(models, ControllerConfig(kind="dfpc", dfpc_s_hat=s_hat))
        assert stack.graphs() == expected
        models.predictor.warm_up(stack.graphs())
        compiled = set(engines)
        assert stack.s_hat is not None
        stack.s_hat(_request())
        assert set(engines) == compiled, f"{s_hat}: the step compiled {set(engines) - compiled} itself"
