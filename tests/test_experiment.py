"""The closed-loop experiment: trials in the lockstep sim end to end, reproducibility, the
oracle forward model against the world it rolls forward, tables and plots."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from workstation.cli import main as cli
from workstation.experiment.config import ExperimentConfig
from workstation.experiment.metrics import TrialMetrics
from workstation.experiment.results import ROW_FIELDS, TrialResult, TrialSpec, plan_trials
from workstation.experiment.tables import render_tables

# A short push keeps each trial to about a second of CPU; contact still comes mid-push.
SHORT = """
[experiment]
linear_duration_s = 1.0
circular_duration_s = 1.0
settle_s = 0.1
"""


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained but complete model folder, small enough for eager inference in a test."""
    from workstation.models.clm import CLM, CLMConfig
    from workstation.models.folder import save_model_folder
    from workstation.models.scaling import PoseScaler
    from workstation.models.tfm import TFM, TFMConfig

    torch.set_num_threads(1)
    torch.manual_seed(0)
    # context 2, horizon 3: a fifth of the full model's rollout, same code path
    tfm = TFM(TFMConfig(context=2, horizon=3, enc_channels=(4, 8), dec_channels=4, output="thesis")).eval()
    clm = CLM(CLMConfig(conv_channels=(4, 4), hidden=(8, 4))).eval()
    scaler = PoseScaler.fit(np.array([[-0.1, -0.1, 0.2, -3.2, -0.6, -0.6], [0.1, 0.1, 0.4, 3.2, 0.6, 0.6]]))
    return save_model_folder(tmp_path_factory.mktemp("model") / "tiny", tfm=tfm, clm=clm, scaler=scaler)


@pytest.fixture
def short_config(tmp_path: Path) -> Path:
    p = tmp_path / "short.toml"
    p.write_text(SHORT)
    return p


def experiment(args: list[str]) -> int:
    return cli(["experiment", "--no-progress", "--threads", "1", *args])


@pytest.mark.slow
def test_one_trial_per_controller_runs_to_the_end(tmp_path: Path, tiny_model: Path,
                                                  short_config: Path) -> None:
    out = tmp_path / "exp.json"
    rows_asked = ["open-loop", "pd", "dfpc", "pd-rate", "dfpc-rate", "dfpc-pred", "dfpc-tfm", "dfpc-oracle"]
    rc = experiment(["--controllers", ",".join(rows_asked), "--trajectories", "linear", "--latency", "config",
                     "--scenes", "single", "--zones", "2", "--repeats", "1", "--seed", "3",
                     "--model", str(tiny_model), "--backend", "eager", "--config", str(short_config),
                     "--json", str(out), "--plots", str(tmp_path / "plots"),
                     "--rerun", f"save:{tmp_path / 'exp.rrd'}"])
    assert rc == 0
    data = json.loads(out.read_text())
    assert list(data) == ["seed", "rows", "seed_status", "latency", "paired", "gamma"] and data["seed"] == 3
    assert data["seed_status"] == "unregistered" and data["latency"]["mode"] == "config"
    rows = data["rows"]
    assert [r["controller"] for r in rows] == rows_asked
    for r in rows:
        assert tuple(r) == ROW_FIELDS
        assert (r["trajectory"], r["scene"], r["zone"], r["trials"]) == ("linear", "single", 2, 1)
        assert all(math.isfinite(v) for v in r.values() if isinstance(v, float))
        assert r["max_disp_mean"] > 0.0  # every trial touched the stem
    cfg = ExperimentConfig()
    assert [r["comp_ms_mean"] for r in rows] == [cfg.latency_ms(c) for c in rows_asked]
    assert rows[0]["action_integral_mean"] == 0.0  # open loop never corrects
    # One paired comparison per row beside open loop and d-FPC, and the thesis chain against PD,
    # each on the one scene.
    assert [(p["a"], p["b"], p["n"]) for p in data["paired"]] == [
        ("pd", "open-loop", 1), *(("dfpc", c, 1) for c in rows_asked if c not in ("open-loop", "dfpc")),
        ("dfpc-tfm", "pd", 1)]
    assert {g["gamma"] for g in data["gamma"]} == {0.05, 0.1, 0.2, 0.3}
    timings = json.loads((tmp_path / "exp.timings.json").read_text())["measured_compute_ms"]
    assert set(timings) == set(rows_asked)
    assert all(t["steps"] > 0 and t["p50"] > 0 for t in timings.values())
    assert (tmp_path / "plots" / "fig_6_4_single_linear.png").stat().st_size > 10_000

    from rerun.chunk import RrdReader

    paths = {str(c.entity_path) for c in RrdReader(str(tmp_path / "exp.rrd")).store().stream()}
    for c in rows_asked:
        assert f"/trials/linear/single/z2/r0/{c}/s_true" in paths, paths


@pytest.mark.slow
def test_the_same_seed_gives_the_same_json(tmp_path: Path, tiny_model: Path, short_config: Path) -> None:
    def run(seed: int, name: str) -> str:
        path = tmp_path / name
        assert experiment(["--controllers", "open-loop,pd,dfpc", "--trajectories", "linear",
                           "--scenes", "single", "--zones", "1", "--repeats", "1", "--seed", str(seed),
                           "--latency", "fixed:5",
                           "--model", str(tiny_model), "--backend", "eager",
                           "--config", str(short_config), "--json", str(path)]) == 0
        return path.read_text()

    first, second = run(11, "a.json"), run(11, "b.json")
    assert first == second
    assert run(12, "c.json") != first  # another seed draws other scenes


def test_every_controller_meets_the_same_scenes() -> None:
    specs = plan_trials(5, ["open-loop", "pd", "dfpc"], ["linear", "circular"], ["single", "cluster"],
                        [1, 2, 3], 2)
    assert len(specs) == 3 * 2 * 2 * 3 * 2
    by_scene: dict[tuple[str, str, int, int], set[tuple[int, int]]] = {}
    for s in specs:
        by_scene.setdefault(s.scene_key, set()).add((s.scene_seed, s.direction))
    assert all(len(v) == 1 for v in by_scene.values())  # one scene per key, whatever the controller
    assert len({next(iter(v))[0] for v in by_scene.values()}) == len(by_scene)  # and all different
    assert plan_trials(5, ["pd"], ["linear"], ["single"], [1], 1) != plan_trials(6, ["pd"], ["linear"],
                                                                                 ["single"], [1], 1)


def test_oracle_predicts_what_the_world_then_does() -> None:
    """Rolled forward over the reference with no correction, the oracle's future s is the s the
    uncorrected world then has at those frame instants; the world is left as it was."""
    from protocol.messages import PushSpec
    from workstation.bridge.limits import Limits
    from workstation.bridge.motion import MotionGenerator
    from workstation.bridge.watchdog import CommandWatchdog
    from workstation.experiment.oracle import OracleForwardModel
    from workstation.experiment.runner import EPOCH_WALL_NS
    from workstation.sim.scene import SceneConfig
    from workstation.sim.world import SimWorld

    world = SimWorld(SceneConfig(scene="single", zone=3, seed=4), timestep_s=0.001)
    limits = Limits()
    motion = MotionGenerator(limits, CommandWatchdog("panda0", limits.yaw_rate_rad_s,
                                                     limits.absurd_yaw_rate_rad_s), 0.001)
    motion.start_push(PushSpec("linear", 0.05, 1.5, 1), 1)
    oracle = OracleForwardModel(world, motion, horizon=6, frame_rate_hz=60.0, locator=None)

    def step() -> None:
        _, q = world.finger_pose()
        out = motion.step(q, EPOCH_WALL_NS + world.steps * 1_000_000)
        world.step(out.linear_m_s, out.angular_rad_s)

    for _ in range(2000):  # until the stem has been touched for a while
        step()
        if world.truth().in_contact and world.steps > 700:
            break
    assert world.truth().in_contact
    before = world.truth().s
    steps_before = world.steps
    s_now, future = oracle.future_s(EPOCH_WALL_NS + world.steps * 1_000_000)
    assert world.steps == steps_before and world.truth().s == before  # untouched
    assert s_now == before
    actual = []
    for k in range(1, 7):
        while world.steps < steps_before + round(k * 1000 / 60):
            step()
        actual.append(world.truth().s)
    assert np.all(np.isfinite(future))
    assert np.max(np.abs(future - np.asarray(actual, float))) < 5e-3, (future, actual)
    assert abs(future[-1] - s_now) > 1e-3  # the stem does move along the finger over the horizon


def test_oracle_rolls_out_a_held_yaw_rate_as_the_world_then_does() -> None:
    """With a residual yaw rate commanded over the horizon, the oracle's future s is the s the
    world has when the bridge's own watchdog is sent that command; and it differs from the
    uncorrected roll-out, so the rate does reach the twin's motion generator."""
    from protocol.messages import PushSpec, YawCommand
    from workstation.bridge.limits import Limits
    from workstation.bridge.motion import MotionGenerator
    from workstation.bridge.watchdog import CommandWatchdog
    from workstation.experiment.oracle import OracleForwardModel
    from workstation.experiment.runner import EPOCH_WALL_NS
    from workstation.sim.scene import SceneConfig
    from workstation.sim.world import SimWorld

    world = SimWorld(SceneConfig(scene="single", zone=2, seed=9), timestep_s=0.001)
    limits = Limits()
    watchdog = CommandWatchdog("panda0", limits.yaw_rate_rad_s, limits.absurd_yaw_rate_rad_s)
    motion = MotionGenerator(limits, watchdog, 0.001)
    motion.start_push(PushSpec("linear", 0.05, 1.5, 1), 1)
    oracle = OracleForwardModel(world, motion, horizon=10, frame_rate_hz=60.0, locator=None)

    def now() -> int:
        return EPOCH_WALL_NS + world.steps * 1_000_000

    def step() -> None:
        _, q = world.finger_pose()
        out = motion.step(q, now())
        world.step(out.linear_m_s, out.angular_rad_s)

    while not (world.truth().in_contact and world.steps > 700) and world.steps < 2000:
        step()
    assert world.truth().in_contact
    start = world.steps
    _, held = oracle.future_s(now(), yaw_rate_rad_s=0.8)
    _, uncorrected = oracle.future_s(now())
    assert world.steps == start
    watchdog.submit(YawCommand(robot_id="panda0", seq=1, stamp_wall_ns=now(), yaw_rate_rad_s=0.8,
                               pivot=watchdog.pivot, valid_for_ms=1e9, frame_seq=0,
                               frame_capture_wall_ns=0), now())
    actual = []
    for k in range(1, 11):
        while world.steps < start + round(k * 1000 / 60):
            step()
        actual.append(world.truth().s)
    held_error = np.max(np.abs(held - np.asarray(actual, float)))
    # The uncorrected roll-out is further off: the held rate is what the world then did.
    assert held_error < 1e-3 and held_error < 0.5 * np.max(np.abs(uncorrected - np.asarray(actual, float)))


def test_a_frame_hook_that_rolls_the_world_forward_leaves_the_trial_as_it_was() -> None:
    """studies/action_effect.py probes every control step with oracle roll-outs: the hook
    is called once a frame of the push, and the trial's stem locations are those of the same
    trial run without it."""
    from workstation.experiment.oracle import OracleForwardModel
    from workstation.experiment.runner import run_trial

    cfg = ExperimentConfig(linear_duration_s=1.0, settle_s=0.1)
    spec = plan_trials(3, ["open-loop"], ["linear"], ["single"], [2], 1)[0]
    calls = []

    def hook(world: Any, motion: Any, now_ns: int) -> None:
        oracle = OracleForwardModel(world, motion, 4, cfg.frame_rate_hz, None)
        calls.append(oracle.future_s(now_ns, 0.7)[1])

    plain = run_trial(spec, cfg, None)
    probed = run_trial(spec, cfg, None, frame_hook=hook)
    assert len(calls) == len(probed.t_s) > 30
    assert probed.t_s == plain.t_s
    a = np.array([np.nan if v is None else v for v in plain.s_true])
    b = np.array([np.nan if v is None else v for v in probed.s_true])
    assert np.array_equal(np.isnan(a), np.isnan(b)) and np.nanmax(np.abs(a - b)) < 1e-6


def test_a_loop_hook_swaps_the_controller_that_drives_the_trial() -> None:
    """studies/pfc_trials.py replaces the trial loop's controller through ``loop_hook``: it is
    called once, before the push, with the loop and the live world, and the controller it puts
    in is the one whose commands the trial records."""
    from workstation.control.controllers import ControlInput, Controller, ControlOutput
    from workstation.control.loop import ControlLoop
    from workstation.experiment.runner import run_trial
    from workstation.sim.world import SimWorld

    class Constant(Controller):
        def step(self, inp: ControlInput) -> ControlOutput:
            return ControlOutput(0.25, 0.25, (), True)

    cfg = ExperimentConfig(linear_duration_s=0.6, settle_s=0.1)
    spec = plan_trials(3, ["open-loop"], ["linear"], ["single"], [2], 1)[0]
    seen: list[tuple[Any, Any]] = []

    def hook(loop: Any, world: Any, motion: Any) -> None:
        seen.append((loop, world))
        loop.controller = Constant(loop.controller_config)

    plain = run_trial(spec, cfg, None)
    swapped = run_trial(spec, cfg, None, loop_hook=hook)
    assert len(seen) == 1 and isinstance(seen[0][0], ControlLoop) and isinstance(seen[0][1], SimWorld)
    assert set(plain.action_rad_s) == {0.0}
    assert len(swapped.action_rad_s) > 20 and set(swapped.action_rad_s) == {0.25}


@pytest.mark.slow
def test_the_latency_is_measured_at_start_and_a_rerun_from_its_json_gives_the_same_rows(
        tmp_path: Path, tiny_model: Path, short_config: Path) -> None:
    """--latency measured (the default): every row gets its group's bench figure, the rows that run
    d-FPC's predictor the same one; --latency file:JSON applies those figures again, and the rows
    come out the same."""
    def run(name: str, *extra: str) -> dict[str, Any]:
        path = tmp_path / name
        assert experiment(["--controllers", "open-loop,pd,dfpc,dfpc-rate", "--trajectories", "linear",
                           "--scenes", "single", "--zones", "2", "--repeats", "1", "--seed", "101",
                           "--model", str(tiny_model), "--backend", "eager", "--config", str(short_config),
                           "--json", str(path), "--markdown", str(tmp_path / f"{name}.md"), *extra]) == 0
        data: dict[str, Any] = json.loads(path.read_text())
        return data

    first = run("measured.json")
    latency = first["latency"]
    assert latency["mode"] == "measured" and set(latency["measured"]) == {"pd", "dfpc"}
    assert latency["load"] >= 0.0 and latency["cpu"]
    assert all(m["n"] >= 5 and m["p50"] > 0 for m in latency["measured"].values())
    ms = latency["ms"]
    assert ms["open-loop"] == 0.0 and ms["pd"] == latency["measured"]["pd"]["p50"]
    assert ms["dfpc"] == ms["dfpc-rate"] == latency["measured"]["dfpc"]["p50"]
    assert {r["controller"]: r["comp_ms_mean"] for r in first["rows"]} == ms
    assert first["seed_status"] == "tuning"
    md = (tmp_path / "measured.json.md").read_text()
    assert "MEASURED at the start of this run" in md and "TUNING seed" in md
    again = run("again.json", "--latency", f"file:{tmp_path / 'measured.json'}")
    assert again["latency"]["mode"] == "file" and again["latency"]["ms"] == ms
    assert again["rows"] == first["rows"]


@pytest.mark.slow
def test_a_sweep_reruns_the_same_scenes_on_each_plant_value(tmp_path: Path, short_config: Path) -> None:
    """--sweep sim.friction=...: one variant per value, the same scene, and the value reaches the
    world (the stem slides further on a slipperier membrane)."""
    out = tmp_path / "sweep.json"
    assert experiment(["--controllers", "open-loop", "--trajectories", "linear", "--scenes", "single",
                       "--zones", "2", "--repeats", "1", "--seed", "101", "--config", str(short_config),
                       "--sweep", "sim.friction=0.1,1.5", "--json", str(out),
                       "--rerun", f"save:{tmp_path / 'sweep.rrd'}"]) == 0
    data = json.loads(out.read_text())
    assert data["rows"] == []  # nothing ran on the base plant
    sweep = data["sweep"]
    assert [v["variant"] for v in sweep] == ["sim.friction=0.1", "sim.friction=1.5"]
    slippery, grippy = (v["rows"][0]["max_disp_mean"] for v in sweep)
    assert slippery > grippy + 0.01, (slippery, grippy)
    assert all(v["ordering_holds"] is None for v in sweep)  # PD and d-FPC did not run
    from rerun.chunk import RrdReader

    paths = {str(c.entity_path) for c in RrdReader(str(tmp_path / "sweep.rrd")).store().stream()}
    for v in ("sim.friction_0.1", "sim.friction_1.5"):
        assert f"/trials/{v}/linear/single/z2/r0/open-loop/s_true" in paths, paths


@pytest.mark.slow
def test_a_renderer_field_reaches_the_tactile_images(tiny_model: Path) -> None:
    """The plant's [renderer] overrides reach the world's renderer: the same PD trial with the
    sensor noise off reads other CLM locations (the ground truth is the same)."""
    from workstation.control.stack import load_models, load_stack
    from workstation.experiment.plant import Plant
    from workstation.experiment.runner import run_trial

    cfg = ExperimentConfig(linear_duration_s=1.0, settle_s=0.1)
    stack = load_stack(load_models(tiny_model, backend="eager", threads=1))
    spec = plan_trials(101, ["pd"], ["linear"], ["single"], [2], 1)[0]
    membrane = (("renderer", "membrane"),)  # the [renderer] table is the membrane renderer's
    noisy = run_trial(spec, cfg, stack, plant=Plant(sim=membrane))
    clean = run_trial(spec, cfg, stack, plant=Plant(sim=membrane, renderer=(("noise_std", 0.0),)))
    assert noisy.t_s == clean.t_s and len(noisy.s_est) > 10
    assert noisy.s_est != clean.s_est


def _result(controller: str, zone: int, max_disp: float, slips: int) -> TrialResult:
    spec = TrialSpec(controller, "linear", "single", zone, 0, 1, 1)
    action = 0.0 if controller == "open-loop" else 0.4
    m = TrialMetrics(True, 0.5, 0.5, max_disp, slips, 0.1, action, False, 50)
    return TrialResult(spec, m, [0.0], [0.5], [0.0], latency_ms=0.0 if controller == "open-loop" else 18.5)


def test_tables_put_the_thesis_numbers_beside_ours() -> None:
    results = [_result("open-loop", 1, 0.31, 40), _result("pd", 1, 0.21, 20), _result("dfpc", 1, 0.11, 9)]
    md = render_tables(results)
    assert "**Table 6.1" in md and "**Table 6.2" in md and "Table 6.3" not in md
    lines = [ln for ln in md.splitlines() if ln.startswith("| ")]
    rows = {ln.split(" | ")[0].strip("| "): ln for ln in lines[1:4]}
    assert "0.310 ± 0.000 | 0.8 ± 0.2" in rows["Open-loop"]  # ours, then thesis Table 6.1 zone 1
    assert "0.110 ± 0.000 | 0.2 ± 0" in rows["d-FPC"] and "18.50 | 60.49 ± 6" in rows["d-FPC"]
    assert "| 9.0 ± 0.0 | 5 ± 1.2 |" in rows["d-FPC"]


def test_bad_arguments_are_refused_with_a_message(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    with pytest.raises(SystemExit):
        experiment(["--controllers", "open-loop,mpc"])
    assert "mpc" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        experiment(["--zones", "4"])
    assert experiment(["--controllers", "open-loop", "--sweep", "sim.zone=1"]) == 2
    assert "set by each trial" in capsys.readouterr().err
    assert experiment(["--controllers", "open-loop", "--latency", "sometimes"]) == 2
    assert "--latency" in capsys.readouterr().err
    assert experiment(["--quick", "--headline"]) == 2
    bad = tmp_path / "bad.toml"
    bad.write_text("[experiment]\npd_latency_ms = 1e9\n")
    assert experiment(["--controllers", "open-loop", "--config", str(bad)]) == 2
    assert "pd_latency_ms" in capsys.readouterr().err


def test_finished_trials_round_trip_through_json_and_redraw(tmp_path: Path) -> None:
    """benchmarks/figures.py keeps a run's trials as JSON (no pickle) to redraw Fig. 6.4: a real
    open-loop trial comes back equal, field for field, and draws."""
    import json

    from workstation.experiment.plots import write_plots
    from workstation.experiment.results import trials_from_json, trials_to_json
    from workstation.experiment.runner import run_trial

    cfg = ExperimentConfig(linear_duration_s=1.0, settle_s=0.1)
    spec = plan_trials(3, ["open-loop"], ["linear"], ["single"], [2], 1)[0]
    trial = run_trial(spec, cfg, None)
    back = trials_from_json(json.loads(json.dumps(trials_to_json([trial]))))
    assert back == [trial]
    assert write_plots(back, tmp_path)
    with pytest.raises(TypeError):
        trials_from_json([{"spec": {}, "metrics": {}}])  # not a trial: refused, not half-read
