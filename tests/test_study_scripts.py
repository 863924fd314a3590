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
