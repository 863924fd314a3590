"""The study scripts under studies/ refuse bad command lines before doing any work, and share
the pair localiser through its own module rather than each other's private functions."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

STUDIES = Path(__file__).resolve().parent.parent / "studies"


def _script(name: str) -> ModuleType:
    if str(STUDIES) not in sys.path:
        sys.path.insert(0, str(STUDIES))
    return importlib.import_module(name)


Capture = pytest.CaptureFixture[str]


def test_drift_diagnosis_refuses_training_on_the_evaluation_folder(tmp_path: Path, capsys: Capture) -> None:
    data = tmp_path / "eval"
    data.mkdir()
    with pytest.raises(SystemExit) as exc:
        _script("drift_diagnosis").main(["--model", str(tmp_path), "--data", str(data),
                                         "--pair-train", str(data)])
    assert exc.value.code == 2
    assert "--pair-train must not be the evaluation folder" in capsys.readouterr().err


def test_drift_diagnosis_refuses_a_missing_pair_file(tmp_path: Path, capsys: Capture) -> None:
    with pytest.raises(SystemExit) as exc:
        _script("drift_diagnosis").main(["--model", str(tmp_path), "--data", str(tmp_path),
                                         "--pair-load", str(tmp_path / "nope.pt")])
    assert exc.value.code == 2
    assert "nope.pt: no such file" in capsys.readouterr().err


def test_pair_trials_refuse_bad_scales_and_missing_weights(tmp_path: Path, capsys: Capture) -> None:
    weights = tmp_path / "pair.pt"
    weights.write_bytes(b"")
    trials = _script("pair_dfpc_trials")
    with pytest.raises(SystemExit) as exc:
        trials.main(["--pair", str(weights), "--scales", "1,x"])
    assert exc.value.code == 2 and "--scales" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        trials.main(["--pair", str(tmp_path / "missing.pt")])
    assert exc.value.code == 2 and "missing.pt: no such file" in capsys.readouterr().err


def test_drift_finetune_refuses_bad_numbers(tmp_path: Path, capsys: Capture) -> None:
    weights = tmp_path / "pair.pt"
    weights.write_bytes(b"")
    with pytest.raises(SystemExit) as exc:
        _script("drift_finetune").main(["--pair", str(weights), "--data", str(tmp_path), "--out",
                                        str(tmp_path / "out"), "--epochs", "0"])
    assert exc.value.code == 2 and "--epochs" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_gain_sweep_refuses_bad_grids_before_loading_a_model(tmp_path: Path, capsys: Capture) -> None:
    sweep = _script("gain_sweep")
    for argv, message in ((["--controller", "pd", "--kp", "1,x", "--kd", "1"], "--kp"),
                          (["--controller", "pd", "--kp", "1", "--kd", "-1"], "--kd"),
                          (["--controller", "dfpc", "--kp", "1", "--kd", "1", "--zones", "1,4"], "--zones"),
                          (["--controller", "dfpc", "--kp", "1", "--kd", "1", "--model",
                            str(tmp_path / "nope")], "not a folder")):
        with pytest.raises(SystemExit) as exc:
            sweep.main(argv)
        assert exc.value.code == 2 and message in capsys.readouterr().err


def test_action_effect_refuses_bad_numbers(capsys: Capture) -> None:
    script = _script("action_effect")
    for argv, what in ((["--rate", "1.5"], "--rate"), (["--zones", "1,4"], "--zones"),
                       (["--horizon", "0"], "--horizon"), (["--every", "0"], "--every")):
        with pytest.raises(SystemExit) as exc:
            script.main(argv)
        assert exc.value.code == 2 and what in capsys.readouterr().err



def test_no_study_imports_another_study_s_private_names() -> None:
    import ast

    own = {p.stem for p in STUDIES.glob("*.py")}
    for path in STUDIES.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module in own:
                private = [a.name for a in node.names if a.name.startswith("_")]
                assert not private, f"{path.name} imports {private} from {node.module}"


def test_the_pair_localiser_reads_a_drift_per_pair() -> None:
    import torch

    module = _script("pair_localiser")
    torch.manual_seed(0)
    pair = module.pair_net().eval()
    a, b = torch.zeros(4, 3, 64, 64), torch.rand(4, 3, 64, 64)
    with torch.no_grad():
        read = module.pair_read(pair, a, b)
    assert read.shape == (4,) and read.dtype == np.float64 and np.all(np.isfinite(read))


def test_contact_scores_refuses_a_command_line_with_nothing_to_read(tmp_path: Path, capsys: Capture) -> None:
    scores = _script("contact_scores")
    with pytest.raises(SystemExit) as exc:
        scores.main([])
    assert exc.value.code == 2 and "--calibration DIR, --pushes DIR or both" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        scores.main(["--pushes", str(tmp_path / "nope")])
    assert exc.value.code == 2 and "nope: no such folder" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        scores.main(["--pushes", str(tmp_path), "--top-fraction", "0"])
    assert exc.value.code == 2 and "--top-fraction" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        scores.main(["--calibration", str(tmp_path), "--sizes", "64,full"])
    assert exc.value.code == 2 and "--sizes needs --pushes" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        scores.main(["--pushes", str(tmp_path), "--sizes", "4"])
    assert exc.value.code == 2 and "sizes >= 8" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # a folder with no episodes: one line, not a traceback
        scores.main(["--pushes", str(tmp_path)])
    assert exc.value.code == 2 and "no episodes" in capsys.readouterr().err


def test_frame_change_refuses_a_bad_command_line_before_any_work(tmp_path: Path, capsys: Capture) -> None:
    change = _script("frame_change")
    for argv, said in ((["--data", str(tmp_path / "nope")], "nope: no such folder"),
                       (["--data", str(tmp_path)], "no episodes"),
                       (["--data", str(tmp_path), "--horizons", "0,5"], "--horizons must be in 1..60"),
                       (["--data", str(tmp_path), "--horizons", "a"], "--horizons must be integers"),
                       (["--data", str(tmp_path), "--stride", "0"], "--stride must be in 1..100")):
        with pytest.raises(SystemExit) as exc:
            change.main(argv)
        assert exc.value.code == 2 and said in capsys.readouterr().err, argv


def test_contact_delay_refuses_bad_variants_and_thresholds(capsys: Capture) -> None:
    study = _script("contact_delay")
    for args, what in ((["--variants", "128:2"], "SIZE:BLUR:TOP"),
                       (["--variants", "8:0:0.1"], "16 <= SIZE"),
                       (["--thresholds", "0,2"], "thresholds must be > 0"),
                       (["--repeats", "0"], "--repeats")):
        with pytest.raises(SystemExit) as exc:
            study.main(args)
        assert exc.value.code == 2 and what in capsys.readouterr().err, args


def test_pfc_trials_refuses_bad_settings_and_the_evaluation_seeds(capsys: Capture) -> None:
    study = _script("pfc_trials")
    for argv, what in ((["--points", "18,40"], "--points must lie in 1..36"),
                       (["--candidates", "-1,1"], "--candidates"),
                       (["--candidates", "-1,0.5,2"], "--candidates"),
                       (["--candidates", "-1,0.5,x"], "--candidates"),
                       (["--tau", "0"], "--tau"),
                       (["--baselines", "pd,bogus"], "--baselines"),
                       (["--seed", "859296"], "evaluation seed")):
        with pytest.raises(SystemExit) as exc:
            study.main(argv)
        assert exc.value.code == 2 and what in capsys.readouterr().err, argv


def test_action_model_recovers_a_known_linear_response_and_the_forecast_rolls_it_forward() -> None:
    """A synthetic stem that drifts at a constant rate and answers the turn g u through a known
    impulse response: the FIR fit recovers it exactly, and pfc_trials' LinearForecast, fed the
    same history, predicts what the system then does under a turn held from now."""
    model, trials = _script("action_model"), _script("pfc_trials")
    rng = np.random.default_rng(0)
    h_true = np.array([0.0, -0.002, 0.001, 0.004, 0.006, 0.006, 0.004, 0.002])
    horizon, memory, n = 12, len(h_true), 400

    def stem(gu: np.ndarray) -> np.ndarray:
        t = np.arange(len(gu))
        forced = np.array([sum(h_true[m - 1] * gu[i - m] for m in range(1, memory + 1) if i - m >= 0)
                           for i in range(len(gu))])
        return 0.3 + 0.001 * t + forced

    series = []
    for _ in range(3):
        gu = rng.normal(0.0, 0.5, n)
        series.append({"s": stem(gu), "gu": gu, "g": np.array([1.0])})
    x, y = model.design(series, horizon, memory)
    theta = np.linalg.lstsq(x, y, rcond=None)[0]
    assert np.allclose(theta[2 * horizon:], h_true, atol=1e-8)
    coef = {"alpha": theta[:horizon].tolist(), "c": theta[horizon:2 * horizon].tolist(),
            "h": theta[2 * horizon:].tolist()}
    assert min(model.r2_per_k(series, coef)) > 0.999999

    # now is t = 60: the turns commanded before it are known, s_t with them; u is held from t
    past = rng.normal(0.0, 0.5, 60)
    s_hist = stem(np.concatenate([past, [0.0]]))  # s_0 .. s_t (s_t does not depend on u_t)
    forecast = trials.LinearForecast(coef, 1.0 / 60.0)
    forecast.s = list(s_hist[-3:])
    forecast.gu = list(past)
    s_ref = 0.25
    a, b = forecast.errors(s_hist[-1] - s_ref, s_ref, 1.0)
    for u in (-0.7, 0.0, 0.4):
        future = stem(np.concatenate([past, np.full(horizon + 1, u)]))[len(past) + 1:]  # s_{t+1} .. s_{t+H}
        assert np.allclose(s_ref + a + u * b, future[:horizon], atol=1e-9), u


def test_action_model_and_yaw_step_response_refuse_bad_command_lines(tmp_path: Path, capsys: Capture) -> None:
    fit, step = _script("action_model"), _script("yaw_step_response")
    for argv, what in ((["--data", str(tmp_path / "nope"), "--val", str(tmp_path)], "nope: no such folder"),
                       (["--data", str(tmp_path), "--val", str(tmp_path)], "--val must not be one of"),
                       (["--data", str(tmp_path), "--val", str(tmp_path / "v")], "no such folder"),
                       (["--data", str(tmp_path), "--val", str(tmp_path.parent), "--delays", "0,99"],
                        "--delays must lie in")):
        with pytest.raises(SystemExit) as exc:
            fit.main(argv)
        assert exc.value.code == 2 and what in capsys.readouterr().err, argv
    for argv, what in ((["--rate", "0"], "--rate"), (["--zones", "4"], "--zones"),
                       (["--horizon", "0"], "--horizon"), (["--seed", "859296"], "evaluation seed")):
        with pytest.raises(SystemExit) as exc:
            step.main(argv)
        assert exc.value.code == 2 and what in capsys.readouterr().err, argv


def test_the_quadratic_kernel_s_step_response_is_zero_until_its_delay_then_a_parabola() -> None:
    shape = _script("action_model").quadratic_shape(4, 10)
    step = np.cumsum(shape)
    assert np.allclose(step[:4], 0.0) and np.allclose(step[4:], (np.arange(5, 11) - 4) ** 2)


def test_turn_model_refuses_the_tuning_and_evaluation_seeds_and_bad_levels(tmp_path: Path,
                                                                                capsys: Capture) -> None:
    tm = _script("turn_model")
    for argv, what in ((["record", "--seed", "101", "--out", str(tmp_path / "x")], "tuning seed"),
                       (["record", "--seed", "859296", "--out", str(tmp_path / "x")], "evaluation seed"),
                       (["record", "--seed", "11", "--zones", "5", "--out", str(tmp_path / "x")], "--zones"),
                       (["record", "--seed", "11", "--max-level", "2", "--out", str(tmp_path / "x")],
                        "--max-level")):
        with pytest.raises(SystemExit) as exc:
            tm.main(argv)
        assert exc.value.code == 2 and what in capsys.readouterr().err, argv
