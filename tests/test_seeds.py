"""The pre-registered seeds: the committed file says what each seed is for, tuning refuses the
evaluation seeds, and a table on any other seed says so. Nothing here runs a trial on an
evaluation seed."""

from __future__ import annotations

import datetime
import importlib
import sys
from pathlib import Path

import pytest

from protocol.settings import ConfigError
from workstation.experiment.seeds import load_registry, refuse_tuning, seed_status, status_note

STUDIES = Path(__file__).resolve().parent.parent / "studies"


def test_the_committed_registry_holds_the_seeds_issue_19_asks_for() -> None:
    reg = load_registry()
    assert reg.written == datetime.date(2026, 12, 17)
    evaluation = reg.seeds("evaluation")
    assert len(evaluation) >= 3 and {e.purpose for e in reg.entries if e.status == "evaluation"} >= {
        "closed-loop", "robustness", "episodes"}
    assert reg.seeds("tuning") == (101,)
    assert set(reg.seeds("retired")) >= {2026, 424242}
    # No evaluation seed is one the project used before (the tuning seed, the retired ones, the
    # small seeds of the docs' examples and the recordings).
    assert not set(evaluation) & ({101, 2026, 424242} | set(range(100)))
    assert {859296, 567816} <= set(evaluation)
    assert seed_status(evaluation[0]) == "evaluation" and seed_status(7) == "unregistered"
    assert seed_status(2026) == "retired" and seed_status(101) == "tuning"


def test_tables_say_what_their_seed_is() -> None:
    # the second design's seeds carry their own date, the first design's the file's
    assert load_registry().seeds("evaluation", "closed-loop") == (316481, 859296, 553472)
    assert "registered evaluation seed (closed-loop, written 2026-12-18)" in status_note(859296)
    assert "registered evaluation seed (closed-loop, written 2026-12-17)" in status_note(553472)
    assert "NOT a registered evaluation seed" in status_note(7)
    assert "RETIRED" in status_note(2026) and "TUNING" in status_note(101)


def test_tuning_is_refused_on_every_evaluation_seed_and_allowed_on_the_tuning_seed() -> None:
    for seed in load_registry().seeds("evaluation"):
        with pytest.raises(ConfigError, match=r"evaluation seed.*tune on a tuning seed \(101\)"):
            refuse_tuning(seed)
    refuse_tuning(101)
    refuse_tuning(7)


@pytest.mark.parametrize("script,args", [
    ("gain_sweep", ["--controller", "pd", "--kp", "1", "--kd", "1"]),
    ("action_effect", []),
    ("contact_delay", []),
])
def test_study_scripts_refuse_an_evaluation_seed_before_any_work(script: str, args: list[str],
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    if str(STUDIES) not in sys.path:
        sys.path.insert(0, str(STUDIES))
    module = importlib.import_module(script)
    seed = load_registry().seeds("evaluation", "closed-loop")[0]
    with pytest.raises(SystemExit) as exc:
        module.main([*args, "--seed", str(seed)])
    assert exc.value.code == 2
    assert f"seed {seed} is a registered evaluation seed" in capsys.readouterr().err


def test_a_malformed_registry_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "seeds.toml"
    bad.write_text('written = "2026-12-17"\n[[evaluation]]\nseed = 5\npurpose = "closed-loop"\n'
                   '[[retired]]\nseed = 5\nwhy = "x"\n')
    with pytest.raises(ConfigError, match="seed 5 is listed twice"):
        load_registry(bad)
    bad.write_text('[[tuning]]\nseed = 101\n')
    with pytest.raises(ConfigError, match="written must be the date"):
        load_registry(bad)
    bad.write_text('written = "2026-12-17"\n[[evaluation]]\nseed = 8\nwritten = "yesterday"\npurpose = "x"\n')
    with pytest.raises(ConfigError, match="seed 8's written must be the date"):
        load_registry(bad)
    bad.write_text('written = "2026-12-17"\n[[evaluation]]\nseed = 9\n')
    with pytest.raises(ConfigError, match="evaluation seed 9 has no purpose"):
        load_registry(bad)


def test_the_gain_sweep_refuses_a_bad_latency_before_any_work(capsys: pytest.CaptureFixture[str]) -> None:
    if str(STUDIES) not in sys.path:
        sys.path.insert(0, str(STUDIES))
    sweep = importlib.import_module("gain_sweep")
    with pytest.raises(SystemExit) as exc:
        sweep.main(["--controller", "pd", "--kp", "1", "--kd", "1", "--seed", "101",
                    "--latency", "sometimes"])
    assert exc.value.code == 2 and "--latency" in capsys.readouterr().err
