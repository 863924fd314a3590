"""The experiment's analysis on hand-made trials (paired differences, gamma rescoring, the
ordering), the plant sweep's parsing and the latency plans; no trial runs here."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from protocol.settings import ConfigError
from workstation.experiment.analysis import (
    comparisons,
    gamma_rows,
    ordering_holds,
    paired,
    paired_rows,
    slips,
    slips_at,
    sweep_rows,
)
from workstation.experiment.latency import file_plan, fixed_plan, measure_group, parse_latency
from workstation.experiment.metrics import trial_metrics
from workstation.experiment.plant import Plant, base_plant, parse_sweep, sweep_plants
from workstation.experiment.results import (
    CONTROLLERS,
    TrialResult,
    TrialSpec,
    experiment_json,
    row_law,
    write_json,
)
from workstation.experiment.tables import render_tables, sweep_table


def trial(controller: str, repeat: int, s: list[float | None], zone: int = 1,
          variant: str = "") -> TrialResult:
    t = [k / 60 for k in range(len(s))]
    spec = TrialSpec(controller, "linear", "single", zone, repeat, 1000 + repeat, 1, variant)
    return TrialResult(spec, trial_metrics(t, s, None), t, s, [0.0] * len(s))


def sliding(total: float, n: int = 60) -> list[float | None]:
    """A stem sliding by 0.01 a frame (0.6 /s) until it has moved ``total``, then held: max
    displacement ``total``, one slip a 0.01."""
    steps = round(total / 0.01)
    return [0.5 + 0.01 * min(k, steps) for k in range(n)]


def test_paired_differences_pair_by_scene_with_the_standard_error_of_the_differences() -> None:
    a = [trial("dfpc", r, sliding(d)) for r, d in enumerate((0.10, 0.20, 0.30))]
    b = [trial("pd", r, sliding(d)) for r, d in enumerate((0.15, 0.22, 0.40))]
    n, mean, se = paired([*reversed(a), *b], "dfpc", "pd", lambda r: r.metrics.max_disp)
    # differences -0.05, -0.02, -0.10: mean -0.17 / 3, std (ddof 1) 0.040415, / sqrt(3)
    assert n == 3 and mean == pytest.approx(-0.17 / 3) and se == pytest.approx(0.023333, abs=1e-5)
    n, mean, _ = paired([*a, *b[:2]], "dfpc", "pd", lambda r: r.metrics.max_disp)
    assert n == 2 and mean == pytest.approx(-0.035)  # only the scenes both ran
    rows = paired_rows([*a, *b])
    assert [(r["a"], r["b"], r["n"]) for r in rows] == [("dfpc", "pd", 3)]
    assert rows[0]["max_disp_diff"] == pytest.approx(-0.17 / 3)


def test_every_table_compares_pd_with_open_loop_and_d_fpc_with_every_other_row() -> None:
    rows = ["open-loop", "pd", "dfpc", "pd-rate", "dfpc-tfm", "dfpc-oracle"]
    assert comparisons(rows) == [("pd", "open-loop"), ("dfpc", "pd"), ("dfpc", "pd-rate"),
                                 ("dfpc", "dfpc-tfm"), ("dfpc", "dfpc-oracle"), ("dfpc-tfm", "pd")]
    assert comparisons(["open-loop", "pd"]) == [("pd", "open-loop")]
    assert comparisons(["pd", "dfpc-tfm"]) == [("dfpc-tfm", "pd")]  # the chain's own run


def test_gamma_sensitivity_rescores_the_same_trace_at_each_threshold() -> None:
    # 2 frame steps at 0.06 /s, 3 at 0.12 /s, 4 at 0.24 /s
    s = [0.5]
    for rate, steps in ((0.06, 2), (0.12, 3), (0.24, 4)):
        for _ in range(steps):
            s.append(s[-1] + rate / 60)
    r = trial("pd", 0, list(s))
    assert slips(r) == 7  # the project's gamma 0.1 /s, as trial_metrics scored it
    assert [slips_at(g)(r) for g in (0.05, 0.1, 0.2, 0.3)] == [9, 7, 4, 0]
    rows = gamma_rows([r, trial("dfpc", 0, [0.5] * 10)], (0.05, 0.2))
    means = {(x["gamma"], x["controller"]): x["slip_mean"] for x in rows if "controller" in x}
    assert means == {(0.05, "pd"): 9.0, (0.05, "dfpc"): 0.0, (0.2, "pd"): 4.0, (0.2, "dfpc"): 0.0}
    diffs = {x["gamma"]: x["slip_diff"] for x in rows if "a" in x}
    assert diffs == {0.05: -9.0, 0.2: -4.0}


def test_the_ordering_and_the_sweep_summary() -> None:
    def three(variant: str, dfpc: float) -> list[TrialResult]:
        return [trial(c, 0, sliding(d), variant=variant) for c, d in
                (("open-loop", 0.3), ("pd", 0.2), ("dfpc", dfpc))]

    good, bad = three("sim.friction=0.3", 0.1), three("sim.friction=1", 0.25)
    assert ordering_holds(good) is True and ordering_holds(bad) is False
    assert ordering_holds(good[:2]) is None
    rows = sweep_rows([*good, *bad], ["sim.friction=0.3", "sim.friction=1"])
    assert [r["ordering_holds"] for r in rows] == [True, False]
    assert rows[1]["controllers"]["dfpc"]["max_disp_mean"] == pytest.approx(0.25)
    table = sweep_table(rows)
    assert "`sim.friction=1`" in table and "**no**" in table and "| yes |" in table
    assert "PFC" not in table and rows[0]["pfc_ordering_holds"] is None
    # a sweep of PFC: its own columns and ordering, and none of d-FPC's
    pfc = [trial(c, 0, sliding(d), variant="sim.friction=0.3") for c, d in
           (("open-loop", 0.3), ("pd", 0.2), ("pfc", 0.15))]
    rows = sweep_rows(pfc, ["sim.friction=0.3"])
    assert rows[0]["pfc_ordering_holds"] is True and rows[0]["ordering_holds"] is None
    table = sweep_table(rows)
    assert "| PFC − PD max disp. |" in table and "d-FPC" not in table
    assert "| -0.050 ± 0.000 |" in table and table.rstrip().endswith("| yes |")


def test_tables_carry_the_paired_rows_the_gamma_table_and_the_notes() -> None:
    results = [trial(c, r, sliding(d + 0.01 * r)) for r in range(2)
               for c, d in (("open-loop", 0.3), ("pd", 0.2), ("dfpc", 0.1), ("dfpc-rate", 0.1))]
    md = render_tables(results, gammas=(0.1, 0.2), latency_note="Comp. time: MEASURED here",
                       seed_note="Seed 7 is NOT a registered evaluation seed.")
    assert "**Table 6.1: paired differences" in md and "| d-FPC − PD | -0.100 ± 0.000 |" in md
    assert "| d-FPC − rate only | +0.000 ± 0.000 |" in md and "| Rate only | 1 |" in md
    assert "**Gamma sensitivity" in md and "gamma 0.2/s" in md
    assert md.rstrip().endswith("[measured mean wall-clock ms per step during the trials].")
    assert "Seed 7 is NOT a registered evaluation seed." in md and "MEASURED here" in md


def test_every_row_name_maps_to_a_law_and_the_cli_offers_exactly_them() -> None:
    from workstation.commands.experiment import CONTROLLER_CHOICES
    from workstation.control.config import CONTROLLERS as LAWS

    assert CONTROLLER_CHOICES == CONTROLLERS
    for c in CONTROLLERS:
        assert row_law(c).kind in LAWS
    assert row_law("dfpc-tfm").chain and row_law("dfpc-rate-oracle").oracle
    assert row_law("dfpc-rate-oracle").kind == "dfpc-rate"
    with pytest.raises(ValueError, match="unknown controller"):
        row_law("mpc")


def test_a_sweep_takes_any_scene_or_renderer_field_by_name() -> None:
    assert parse_sweep("sim.friction=0.3,0.6,1.0") == ("sim", "friction", [0.3, 0.6, 1.0])
    assert parse_sweep("sim.approach_yaw_rad_range=0.2,0.3:0.4")[2] == [(0.2, 0.2), (0.3, 0.4)]
    assert parse_sweep("renderer.noise_std=0,4")[2] == [0.0, 4.0]
    assert parse_sweep("renderer.young_pa=35000,140000")[2] == [35000.0, 140000.0]
    plants = sweep_plants(Plant(sim=(("friction", 0.7),)), ["sim.friction=0.3", "renderer.noise_std=0"])
    assert [p.label for p in plants] == ["sim.friction=0.3", "renderer.noise_std=0"]
    assert plants[0].scene_config("single", 2, -1, 5).friction == 0.3
    assert plants[1].scene_config("single", 2, -1, 5).friction == 0.7  # the base plant's elsewhere
    assert plants[1].renderer_config().noise_std == 0.0 and plants[0].renderer_config() is None


@pytest.mark.parametrize("spec,message", [
    ("sim.zone=1,2", "set by each trial"),
    ("sim.nope=1", "SceneConfig has no field 'nope'"),
    ("sim.friction=5", "friction must be in"),
    ("renderer.noise_std=-1", "noise_std must be in"),
    ("plant.friction=1", "TABLE one of sim, renderer"),
    ("sim.friction", "expected TABLE.FIELD="),
    ("sim.friction=0.3,0.3", "distinct"),
    ("sim.approach_yaw_rad_range=0.4:0.2", "approach_yaw_rad_range must be"),
])
def test_a_bad_sweep_is_one_clear_error(spec: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_sweep(spec)


def test_the_base_plant_comes_from_the_configs_sim_and_renderer_tables(tmp_path: Path) -> None:
    cfg = tmp_path / "plant.toml"
    cfg.write_text("[sim]\nfriction = 0.8\napproach_yaw_rad_range = [0.2, 0.25]\n[renderer]\nnoise_std = 3\n")
    plant = base_plant(cfg)
    scene = plant.scene_config("cluster", 1, 1, 3)
    assert (scene.friction, scene.approach_yaw_rad_range, scene.scene) == (0.8, (0.2, 0.25), "cluster")
    assert plant.renderer_config().noise_std == 3.0
    cfg.write_text("[sim]\nseed = 4\n")
    with pytest.raises(ConfigError, match="seed are set by each trial"):
        base_plant(cfg)
    assert base_plant(None) == Plant()


def test_latency_plans_fixed_and_from_a_previous_run(tmp_path: Path) -> None:
    rows = ("open-loop", "pd", "dfpc", "dfpc-rate", "dfpc-tfm", "dfpc-oracle")
    assert parse_latency("measured") == ("measured", "") and parse_latency("fixed:18.5") == ("fixed", "18.5")
    for bad in ("fixed", "file:", "guess", "measured:3"):
        with pytest.raises(ConfigError, match="--latency"):
            parse_latency(bad)
    plan = fixed_plan("18.5", rows)
    assert plan.ms == {"open-loop": 0.0, "pd": 18.5, "dfpc": 18.5, "dfpc-rate": 18.5, "dfpc-tfm": 18.5,
                       "dfpc-oracle": 18.5}
    per = fixed_plan("pd=1,dfpc=3,dfpc-tfm=160,dfpc-oracle=4", rows)
    assert per.ms == {"open-loop": 0.0, "pd": 1.0, "dfpc": 3.0, "dfpc-rate": 3.0, "dfpc-tfm": 160.0,
                      "dfpc-oracle": 4.0}
    assert [measure_group(c) for c in rows] == ["open-loop", "pd", "dfpc", "dfpc", "dfpc-tfm", "dfpc"]
    with pytest.raises(ConfigError, match="no figure for dfpc-tfm"):
        fixed_plan("pd=1,dfpc=3", rows)
    with pytest.raises(ConfigError, match=r"\[0, 500\)"):
        fixed_plan("pd=-1", ["pd"])
    previous = tmp_path / "prev.json"
    write_json(previous, experiment_json(7, [], latency=per.to_json()))
    again = file_plan(previous, rows)
    assert again.ms == per.ms and again.mode == "file"
    assert "not measured" in again.note()
    with pytest.raises(ConfigError, match="no figure for pd-rate"):
        file_plan(previous, ["pd-rate"])
    (tmp_path / "junk.json").write_text(json.dumps({"rows": []}))
    with pytest.raises(ConfigError, match=r"latency\.ms"):
        file_plan(tmp_path / "junk.json", rows)


def test_a_comparison_with_no_common_scene_is_null_in_the_json(tmp_path: Path) -> None:
    n, mean, se = paired([trial("pd", 0, sliding(0.1)), trial("dfpc", 1, sliding(0.1))], "dfpc", "pd", slips)
    assert n == 0 and np.isnan(mean) and np.isnan(se)
    path = tmp_path / "x.json"
    write_json(path, {"slip_diff": mean, "n": n})
    assert json.loads(path.read_text()) == {"slip_diff": None, "n": 0}  # strict JSON: no NaN


def test_trials_render_what_the_model_was_trained_on() -> None:
    """A study that runs trials with no plant of its own (studies/gain_sweep.py) must show the
    model the renderer it was trained on (meta.sim_renderer), not the shipped model's; a plant
    whose [sim] table names a renderer keeps it. (The gain sweep once tuned a membrane model on
    the analytic renderer's frames.)"""
    from types import SimpleNamespace

    from workstation.experiment.plant import Plant, model_plant

    def models(meta: dict[str, str]) -> SimpleNamespace:
        return SimpleNamespace(predictor=SimpleNamespace(bundle=SimpleNamespace(meta=meta)))

    assert dict(model_plant(Plant(), models({})).sim)["renderer"] == "membrane"
    analytic = models({"sim_renderer": "analytic-v1"})
    assert dict(model_plant(Plant(), analytic).sim)["renderer"] == "analytic-v1"
    named = Plant(sim=(("renderer", "membrane"),))
    assert model_plant(named, models({"sim_renderer": "analytic-v1"})) is named
    assert model_plant(Plant(), None) == Plant()  # no model folder: the defaults
