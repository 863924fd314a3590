"""PFC on the turn model (workstation/control/pfc.py), the model's fit (workstation/learning/turn.py)
and its place in the model folder, the stack and the experiment."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from workstation.control.config import ControllerConfig
from workstation.control.controllers import PD, ControlInput
from workstation.control.pfc import (
    FEATURES,
    PFC,
    TurnModel,
    TurnModelError,
    design_row,
    features,
    parabola_min,
)
from workstation.learning.turn import SamplesError, fit_turn, load_samples
from workstation.models import DEFAULT_MODEL_DIR
from workstation.models.folder import TURN_FILE, ModelFolderError

N = len(FEATURES)


def _samples(path: Path, w_true: np.ndarray, n: int = 120, seed: int = 1, **extra: object) -> Path:
    """Samples made by a known model: s_{t+k} - s_t = w_k . design_row(phi, g u)."""
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n):
        e_t, v_t = rng.normal(0, 0.05), rng.normal(0, 0.1)
        s_ref, gu = rng.uniform(0.2, 0.8), rng.uniform(-1, 1)
        history = list(rng.normal(0, 0.5, 36))
        x = design_row(features(e_t, v_t, s_ref, history), gu)
        rows.append({"scene": f"1:{i % 12}", "e_t": e_t, "v_t": v_t, "s_ref": s_ref, "s_t": 0.5,
                     "gu_history": history, "gu": gu, "after": list(0.5 + w_true @ x)})
    path.write_text(json.dumps({"seed": 11, "horizon": len(w_true), "residual": False, "samples": rows,
                                **extra}))
    return path


def test_the_fit_recovers_a_state_dependent_gain_and_the_forecast_uses_it(tmp_path: Path) -> None:
    w_true = np.random.default_rng(0).normal(0.0, 0.01, (4, 2 * N))
    model, report = fit_turn(load_samples([_samples(tmp_path / "s.json", w_true)]), ridge=0.0)
    assert np.allclose(model.weights, w_true, atol=1e-9)
    assert min(r for r in report["r2_left_out"] if r is not None) > 0.999999
    history = [0.1, -0.2, 0.3]
    a, b = model.forecast(0.03, 0.9, 0.4, history)
    phi = features(0.03, 0.9, 0.4, history)
    for gu in (-0.5, 0.8):
        assert np.allclose(a + gu * b, 0.03 + w_true @ design_row(phi, gu), atol=1e-12)
    # the ablations: the gain at the fit's mean state; no drift at all
    _, b_fixed = model.forecast(0.03, 0.9, 0.4, history, "fixed-gain")
    assert np.allclose(b_fixed, w_true[:, N:] @ model.mean_phi, atol=1e-9) and not np.allclose(b_fixed, b)
    a_none, _ = model.forecast(0.03, 0.9, 0.4, history, "no-drift")
    assert np.allclose(a_none, 0.03)
    # the JSON round trip keeps every number
    again = TurnModel.from_json(model.to_json())
    assert np.array_equal(again.weights, model.weights) and again.residual is False


def test_samples_with_anything_but_rig_signals_are_refused(tmp_path: Path) -> None:
    w = np.zeros((3, 2 * N))
    good = _samples(tmp_path / "good.json", w)
    data = json.loads(good.read_text())
    data["samples"][5]["s_true"] = 0.4  # the sim's truth in a sample
    (tmp_path / "truth.json").write_text(json.dumps(data))
    with pytest.raises(SamplesError, match="sample 5: expected exactly the fields"):
        load_samples([tmp_path / "truth.json"])
    with pytest.raises(SamplesError, match="unknown fields"):
        load_samples([_samples(tmp_path / "extra.json", w, truth=[0.1])])
    other = _samples(tmp_path / "h4.json", np.zeros((4, 2 * N)))
    with pytest.raises(SamplesError, match="different horizons"):
        load_samples([good, other])
    data = json.loads(good.read_text())
    data["samples"][0]["after"][1] = float("nan")
    (tmp_path / "nan.json").write_text(json.dumps(data))
    with pytest.raises(SamplesError, match="not finite"):
        load_samples([tmp_path / "nan.json"])


def test_a_bad_turn_model_file_is_refused_with_its_name() -> None:
    with pytest.raises(TurnModelError, match=r"x\.json: not valid JSON"):
        TurnModel.from_json("{", "x.json")
    bad = json.loads(TurnModel(np.zeros((3, 2 * N)), np.zeros(N), False).to_json())
    bad["weights"] = [[0.0] * 5]
    with pytest.raises(TurnModelError, match="weights must be"):
        TurnModel.from_json(json.dumps(bad))


def test_the_parabola_refines_the_best_candidate() -> None:
    u = np.array([-1.0, -0.5, 0.0, 0.5, 1.0])
    assert parabola_min(u, (u - 0.2) ** 2) == pytest.approx(0.2)
    assert parabola_min(u, (u + 3.0) ** 2) == -1.0  # the grid's end is kept
    assert parabola_min(u, np.array([3.0, 2.0, 1.0, 1.0, 2.0])) == pytest.approx(0.25)


def _model(horizon: int, drift: float, gain: float, residual: bool = False) -> TurnModel:
    """Every step ahead: drift * k / H and gain * k / H per unit g u, whatever the state."""
    w = np.zeros((horizon, 2 * N))
    k = np.arange(1, horizon + 1) / horizon
    w[:, 0], w[:, N] = drift * k, gain * k
    return TurnModel(w, np.eye(N)[0], residual)


def _inputs(s: list[float], s_ref: float, sign: float) -> list[ControlInput]:
    return [ControlInput(t_s=i / 60.0, in_contact=True, s_t=v, s_ref=s_ref, s_hat=None, sign=sign)
            for i, v in enumerate(s)]


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_pfc_plans_the_turn_that_meets_the_reference_trajectory(sign: float) -> None:
    """One coincidence point, no slide weight: J(u) = (e_t + drift + u gain - e_t exp(-t/tau))^2 is
    a parabola in u, so the plan is its vertex, and the command is g times it."""
    cfg = ControllerConfig(kind="pfc", max_rate_rad_s=1.0, max_accel_rad_s2=1e6, pfc_points=(6,),
                           pfc_rate_weight=0.0, pfc_tau_s=0.2, pfc_every=1)
    pfc = PFC(cfg, turn=_model(6, drift=0.02, gain=0.05))
    outs = [pfc.step(inp) for inp in _inputs([0.52, 0.53, 0.54], 0.50, sign)]
    assert [o.active for o in outs] == [True] * 3
    assert outs[0].raw_rad_s == 0.0 and outs[1].raw_rad_s == 0.0  # no velocity yet: nothing planned
    e_t = 0.04
    expected = (e_t * np.exp(-6 / 60.0 / 0.2) - e_t - 0.02) / 0.05
    assert outs[2].raw_rad_s == pytest.approx(sign * expected, abs=1e-9)
    assert pfc.choices == 1
    # out of contact: zero at once, and the history is forgotten
    off = pfc.step(ControlInput(t_s=0.1, in_contact=False, s_t=None, s_ref=None, s_hat=None))
    assert off.action_rad_s == 0.0 and not off.active
    again = pfc.step(_inputs([0.52], 0.5, sign)[0])
    assert again.raw_rad_s == 0.0


def test_pfc_with_a_residual_model_adds_its_plan_to_pd() -> None:
    cfg = ControllerConfig(kind="pfc", max_rate_rad_s=1.0, max_accel_rad_s2=1e6, pfc_points=(6,),
                           pfc_rate_weight=0.0, pfc_every=1, pd_kp=2.0, pd_kd=0.0)
    plain = PFC(cfg, turn=_model(6, drift=0.02, gain=0.05))
    residual = PFC(cfg, turn=_model(6, drift=0.02, gain=0.05, residual=True))
    pd = PD(cfg)
    for inp in _inputs([0.52, 0.53, 0.54], 0.50, 1.0):
        a, b, c = plain.step(inp), residual.step(inp), pd.step(inp)
    assert b.raw_rad_s == pytest.approx(a.raw_rad_s + c.raw_rad_s, abs=1e-12)
    assert c.raw_rad_s == pytest.approx(-2.0 * 0.04)


def test_pfc_refuses_to_run_without_a_turn_model_or_beyond_its_horizon() -> None:
    with pytest.raises(ValueError, match="train turn"):
        PFC(ControllerConfig(kind="pfc"))
    with pytest.raises(ValueError, match="horizon is 6"):
        PFC(ControllerConfig(kind="pfc", pfc_points=(6, 12)), turn=_model(6, 0.0, 0.1))
    for bad in ({"pfc_candidates": (0.5, 1.0, 2.0)}, {"pfc_points": (18, 9)}, {"pfc_tau_s": 0.0},
                {"pfc_every": 0}, {"pfc_rate_weight": -1.0}):
        with pytest.raises(ValueError, match="pfc_"):
            replace(ControllerConfig(), **bad)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of the shipped folder with a turn model fitted by the command line."""
    from workstation.cli import main

    d = tmp_path_factory.mktemp("pfc") / "model"
    shutil.copytree(DEFAULT_MODEL_DIR, d)
    (d / TURN_FILE).unlink(missing_ok=True)
    w = np.zeros((36, 2 * N))
    w[:, N] = np.linspace(0.001, 0.04, 36)  # a positive gain growing to 0.04 per rad/s at 0.6 s
    samples = _samples(d.parent / "s.json", w, n=200)
    assert main(["train", "turn", "--samples", str(samples), "--out", str(d)]) == 0
    return d


def test_train_turn_signs_the_model_into_the_folder_and_a_changed_file_is_refused(folder: Path,
                                                                                  tmp_path: Path) -> None:
    from workstation.control.stack import load_turn

    manifest = json.loads((folder / "model.json").read_text())
    assert TURN_FILE in manifest["files"] and manifest["meta"]["turn"]["samples"] == 200
    assert manifest["meta"]["turn"]["labels"].startswith("the CLM's readings")
    assert "clm" in manifest["meta"]  # the rest of the meta is kept
    turn = load_turn(folder)
    assert turn is not None and turn.horizon == 36
    changed = tmp_path / "changed"
    shutil.copytree(folder, changed)
    text = (changed / TURN_FILE).read_text()
    (changed / TURN_FILE).write_text(text.replace("0.0", "0.5", 1))
    with pytest.raises(ModelFolderError, match="does not match"):
        load_turn(changed)


def test_train_turn_refuses_bad_command_lines_and_changes_nothing(folder: Path, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    from workstation.cli import main

    before = (folder / "model.json").read_bytes()
    for argv, what in ((["train", "turn", "--out", str(folder)], "--samples FILE,FILE is required"),
                       (["train", "turn", "--samples", str(tmp_path / "nope.json"), "--out", str(folder)],
                        "cannot read"),
                       (["train", "turn", "--samples", "x.json", "--out", str(tmp_path / "none")],
                        "model folder not found"),
                       (["train", "clm", "--data", str(tmp_path), "--samples", "x.json",
                         "--out", str(tmp_path)], "--samples is for train turn")):
        assert main(argv) == 2
        assert what in capsys.readouterr().err, argv
    assert (folder / "model.json").read_bytes() == before


def test_a_pfc_row_runs_in_the_lockstep_sim_and_turns_the_wrist(folder: Path) -> None:
    """The experiment's pfc row on the real sim and the folder's CLM: in contact, it plans and
    commands turns; the stack refuses the row for a folder with no turn model."""
    import torch

    from workstation.control.stack import load_models, load_stack
    from workstation.experiment.config import ExperimentConfig
    from workstation.experiment.results import plan_trials
    from workstation.experiment.runner import run_trial

    torch.set_num_threads(1)
    stack = load_stack(load_models(folder))
    spec = plan_trials(7, ["pfc"], ["linear"], ["single"], [3], 1)[0]
    result = run_trial(spec, ExperimentConfig(), stack, latency_ms=7.5)
    assert result.metrics.action_integral > 0.05 and np.isfinite(result.metrics.max_disp)
    bare = tmp_folder_without_turn(folder)
    with pytest.raises(ValueError, match="needs a model folder with a turn model"):
        load_stack(load_models(bare)).loop("pfc")


def tmp_folder_without_turn(folder: Path) -> Path:
    from workstation.models.folder import save_model_folder

    bare = folder.parent / "bare"
    if not bare.exists():
        shutil.copytree(folder, bare)
        (bare / TURN_FILE).unlink()
        save_model_folder(bare)  # re-sign without it
    return bare
