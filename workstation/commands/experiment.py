"""``tfm-workstation experiment``: the thesis's closed-loop comparison in the lockstep sim.

    tfm-workstation experiment --quick --seed 7 --json exp.json --plots plots/
    tfm-workstation experiment --headline --seed 553472 --json headline.json --markdown headline.md
    tfm-workstation experiment --controllers open-loop,pd,dfpc --trajectories linear --scenes single \\
        --seed 929855 --sweep sim.friction=0.3,0.5,1.0 --sweep renderer.noise_std=0,2,5 --json sweep.json

Every trial is a fresh scene drawn from the seed, the same scene for every controller;
metrics come from the ground-truth stem location (docs/experiments.md). Prints the
three tables of thesis chapter 6 beside the thesis's numbers, each with its paired
differences on the same scenes, then the gamma sensitivity (and, with --sweep, the robustness
table first); every note says whether the seed is a registered evaluation seed
(workstation/experiment/seeds.toml). The latency applied in sim time is measured on this
machine at start unless --latency fixes it; the JSON (docs/protocol.md "experiment") records
it, and with fixed latencies is the same for the same seed. Wall-clock compute times during
the trials, which vary run to run, go to ``--timings FILE`` (default: beside the JSON as
``<name>.timings.json``).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from protocol.settings import ConfigError
from workstation.models import model_folder

log = logging.getLogger(__name__)

# The rows (workstation/experiment/results.py CONTROLLERS; docs/experiments.md, "Rows").
CONTROLLER_CHOICES = ("open-loop", "pd", "dfpc", "pd-rate", "dfpc-rate", "dfpc-pred", "dfpc-tfm",
                      "dfpc-oracle", "pd-rate-oracle", "dfpc-rate-oracle", "dfpc-pred-oracle",
                      "pfc", "pfc-fixed-gain", "pfc-no-drift")


def _csv(choices: tuple[str, ...]) -> Any:
    def parse(text: str) -> tuple[str, ...]:
        items = tuple(x.strip() for x in text.split(",") if x.strip())
        bad = [x for x in items if x not in choices]
        if not items or bad:
            raise argparse.ArgumentTypeError(f"expected a comma-separated subset of {','.join(choices)}, "
                                             f"got {text!r}")
        return tuple(dict.fromkeys(items))
    return parse


def _zones(text: str) -> tuple[int, ...]:
    try:
        zones = tuple(dict.fromkeys(int(x) for x in text.split(",") if x.strip()))
    except ValueError:
        zones = ()
    if not zones or any(z not in (1, 2, 3) for z in zones):
        raise argparse.ArgumentTypeError(f"zones are a comma-separated subset of 1,2,3, got {text!r}")
    return zones


def _gammas(text: str) -> tuple[float, ...]:
    try:
        values = tuple(dict.fromkeys(float(x) for x in text.split(",") if x.strip()))
    except ValueError:
        values = ()
    if not values or not all(0.0 < v < 100.0 for v in values):
        raise argparse.ArgumentTypeError(f"--gammas takes comma-separated rates > 0 (/s), got {text!r}")
    return values


def _rerun(text: str) -> Path:
    if not text.startswith("save:") or len(text) <= 5:
        raise argparse.ArgumentTypeError(f"--rerun takes save:FILE, got {text!r}")
    return Path(text[5:])


EXAMPLE = "tfm-workstation experiment --quick --seed 11 --json runs/quick.json --markdown runs/quick.md"


def add_parser(sub: Any) -> None:
    p = sub.add_parser("experiment", help="closed-loop comparison of the controllers (lockstep sim)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--controllers", type=_csv(CONTROLLER_CHOICES),
                   help="comma-separated rows (default open-loop,pd,dfpc,pd-rate,dfpc-rate,dfpc-pred,"
                        "dfpc-tfm,dfpc-oracle,pfc,pfc-fixed-gain,pfc-no-drift; --quick: open-loop,pd,dfpc)")
    p.add_argument("--trajectories", type=_csv(("linear", "circular")), help="default linear,circular")
    p.add_argument("--scenes", type=_csv(("single", "cluster")), help="default single,cluster")
    p.add_argument("--zones", type=_zones, help="initial contact zones (default 1,2,3)")
    p.add_argument("--repeats", type=int, help="scenes per cell (default 20; --quick: 2)")
    p.add_argument("--seed", type=int, default=0,
                   help="master seed: every scene is drawn from it (registered seeds: "
                        "workstation/experiment/seeds.toml)")
    p.add_argument("--quick", action="store_true",
                   help="a small subset (single stem, linear, 3 controllers x 3 zones x 2 repeats)")
    p.add_argument("--headline", action="store_true",
                   help="Table 6.1 only (single stem, linear push), every row, 20 scenes a zone")
    p.add_argument("--latency", default=None, metavar="SPEC",
                   help="latency applied in sim time: measured (default: a short bench of each controller's "
                        "step at start), fixed:MS, fixed:ROW=MS,..., file:PREVIOUS.json, config "
                        "([experiment] *_latency_ms; the default with --bench-json)")
    p.add_argument("--sweep", action="append", default=[], metavar="TABLE.FIELD=V1,V2,...",
                   help="robustness sweep: rerun the selection for each value of a [sim] (SceneConfig) or "
                        "[renderer] (RendererConfig) field, one field at a time; repeatable; lo:hi for a "
                        "range field")
    p.add_argument("--gammas", type=_gammas, default=None,
                   help="slip thresholds (/s) the gamma-sensitivity table rescores the trials at "
                        "(default 0.05,0.1,0.2,0.3)")
    p.add_argument("--json", type=Path, metavar="FILE", help="write the experiment JSON (docs/protocol.md)")
    p.add_argument("--timings", type=Path, metavar="FILE",
                   help="measured compute times per step (default: <json>.timings.json)")
    p.add_argument("--markdown", type=Path, metavar="FILE", help="also write the tables to FILE")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write Fig. 6.4-style PNGs into DIR")
    p.add_argument("--rerun", type=_rerun, metavar="save:FILE", help="record every trial to a .rrd")
    p.add_argument("--model", type=model_folder, metavar="DIR",
                   help="model folder or shipped name (default, small-tfm); default: the shipped default")
    p.add_argument("--backend", default="auto", choices=("auto", "eager", "openvino", "onnxruntime"),
                   help="inference path for TFM and CLM (default auto, as `run`)")
    p.add_argument("--threads", type=int, default=None, help="CPU threads for inference (default: all)")
    p.add_argument("--bench-json", type=Path, metavar="FILE",
                   help="take the modelled latencies from a `tfm-workstation bench --json` file")
    p.add_argument("--config", type=Path, metavar="FILE",
                   help="TOML with [experiment], [controller] and [contact] tables; the last two "
                        "are laid over the gains the model folder ships (its controller.toml)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=main, config_tables=("experiment", "controller", "contact", "sim", "renderer"))


def _load_models(args: argparse.Namespace) -> Any:
    """The model folder for the trials, or None (after saying why) when it cannot be loaded."""
    from workstation.control.stack import load_models

    try:
        return load_models(args.model, backend=args.backend, threads=args.threads)
    except Exception as exc:
        print(f"tfm-workstation experiment: cannot load the model folder "
              f"{args.model or '(default)'}: {exc}", file=sys.stderr)
        return None


def _write_outputs(args: argparse.Namespace, results: Any, tables: str, models: Any,
                   extra: dict[str, Any]) -> None:
    """--markdown, --json (and its timings file beside it), --timings, --plots."""
    from workstation.experiment.plots import write_plots
    from workstation.experiment.results import experiment_json, timings_json, write_json

    if args.markdown is not None:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(tables)
    if args.json is not None:
        write_json(args.json, experiment_json(args.seed, results, **extra))
        timings = args.timings or args.json.with_name(args.json.stem + ".timings.json")
        info = timings_json(results)
        if models is not None:
            info["inference"] = {"backend": models.backend, "precision": models.precision}
        write_json(timings, info)
        print(f"wrote {args.json} and {timings}", file=sys.stderr)
    elif args.timings is not None:
        write_json(args.timings, timings_json(results))
    if args.plots is not None:
        for path in write_plots([r for r in results if not r.spec.variant], args.plots):
            print(f"wrote {path}", file=sys.stderr)


def _selection(args: argparse.Namespace) -> Any:
    from workstation.experiment.experiment import FULL, HEADLINE, QUICK, Selection

    if args.quick and args.headline:
        raise ConfigError("--quick and --headline are two different selections: give one")
    base = QUICK if args.quick else HEADLINE if args.headline else FULL
    repeats = base.repeats if args.repeats is None else args.repeats
    if repeats < 1 or repeats > 1000:
        raise ConfigError(f"--repeats must be in 1..1000, got {repeats}")
    if args.seed < 0:
        raise ConfigError(f"--seed must be >= 0, got {args.seed}")
    return Selection(args.controllers or base.controllers, args.trajectories or base.trajectories,
                     args.scenes or base.scenes, args.zones or base.zones, repeats)


def _latency(args: argparse.Namespace, cfg: Any, stack: Any, controllers: tuple[str, ...]) -> Any:
    """The latency plan of the run (workstation/experiment/latency.py)."""
    from workstation.experiment.latency import latency_plan

    spec = args.latency or ("config" if args.bench_json else "measured")
    return latency_plan(spec, cfg, stack, controllers, log=lambda line: print(line, file=sys.stderr))


def _report(args: argparse.Namespace, results: list[Any], plan: Any, variants: list[str]
            ) -> tuple[str, dict[str, Any]]:
    """The markdown tables and the JSON's analysis sections."""
    from workstation.experiment import analysis
    from workstation.experiment.results import cell_rows
    from workstation.experiment.seeds import seed_status, status_note
    from workstation.experiment.tables import render_tables, sweep_table

    base = [r for r in results if not r.spec.variant]
    gammas = args.gammas or analysis.GAMMAS
    tables = render_tables(base, gammas=gammas, latency_note=plan.note(), seed_note=status_note(args.seed))
    extra: dict[str, Any] = {"seed_status": seed_status(args.seed), "latency": plan.to_json(),
                             "paired": analysis.paired_rows(base), "gamma": analysis.gamma_rows(base, gammas)}
    if variants:
        sweep = analysis.sweep_rows(results, variants)
        for row in sweep:
            row["rows"] = cell_rows(r for r in results if r.spec.variant == row["variant"])
        extra["sweep"] = sweep
        tables = sweep_table(sweep) + "\n\n" + tables
    return tables, extra


def _plants(args: argparse.Namespace) -> tuple[dict[str, Any], list[str]]:
    """The plant of every variant (base: "" unless sweeping) and the sweep's variant labels."""
    from workstation.experiment.plant import base_plant, sweep_plants

    base = base_plant(args.config)
    if not args.sweep:
        return {"": base}, []
    plants = sweep_plants(base, args.sweep)
    return {p.label: p for p in plants}, [p.label for p in plants]


def _model_renderer(plants: dict[str, Any], models: Any) -> dict[str, Any]:
    """Trials render what the model was trained on, unless the [sim] table or a sweep says which
    renderer (workstation/experiment/plant.py: model_plant)."""
    from workstation.experiment.plant import model_plant

    out = {key: model_plant(plant, models) for key, plant in plants.items()}
    rendered = sorted({dict(p.sim).get("renderer", "the default") for p in out.values()})
    log.info("trials render with the %s renderer (the model's unless [sim] renderer is set)",
             ", ".join(str(r) for r in rendered))
    return out


def main(args: argparse.Namespace) -> int:
    from protocol.cli import INTERRUPTED_EXIT
    from protocol.settings import load_section
    from workstation.control.stack import load_stack
    from workstation.experiment.config import ExperimentConfig, with_bench_latency
    from workstation.experiment.experiment import RerunTrials, TrialsInterrupted, run_trials
    from workstation.experiment.results import plan_trials

    sel = _selection(args)
    try:
        cfg = load_section(ExperimentConfig, args.config, "experiment")
    except ValueError as exc:
        raise ConfigError(f"[experiment]: {exc}") from None
    if args.bench_json is not None:
        cfg = with_bench_latency(cfg, args.bench_json)
    plants, variants = _plants(args)
    models = None
    needs_clm = cfg.s_t_source == "clm" and any(c != "open-loop" for c in sel.controllers)
    if any(c not in ("open-loop", "pd") for c in sel.controllers) or needs_clm or args.model is not None:
        models = _load_models(args)
        if models is None:
            return 2
        log.info("models: %s backend, %s", models.backend, models.precision)
    stack = load_stack(models, args.config, model_dir=args.model)
    plants = _model_renderer(plants, models)
    plan = _latency(args, cfg, stack, sel.controllers)

    specs = plan_trials(args.seed, sel.controllers, sel.trajectories, sel.scenes, sel.zones, sel.repeats,
                        variants or ("",))
    variants_note = f", {len(variants)} plant variants" if variants else ""
    print(f"{len(specs)} trials: controllers {','.join(sel.controllers)}, trajectories "
          f"{','.join(sel.trajectories)}, scenes {','.join(sel.scenes)}, "
          f"zones {','.join(map(str, sel.zones))}, {sel.repeats} repeats, seed {args.seed}{variants_note}; "
          f"latency ({plan.mode}, ms of sim time) "
          + ", ".join(f"{c} {plan.ms[c]:g}" for c in sel.controllers), file=sys.stderr)
    recording = RerunTrials(args.rerun) if args.rerun is not None else None
    interrupted = False
    try:
        try:
            results = run_trials(specs, cfg, stack, progress=not args.no_progress, recording=recording,
                                 latency_ms=plan.ms, plants=plants)
        except TrialsInterrupted as exc:  # Ctrl-C: the finished trials are written, marked partial
            results, interrupted = exc.results, True
            print(f"\ninterrupted (Ctrl-C) after {len(results)} of {exc.planned} trials: the tables and "
                  f"files below cover those only", file=sys.stderr)
            if not results:
                return INTERRUPTED_EXIT
        tables, extra = _report(args, results, plan, variants)
        if recording is not None:
            recording.log_tables(tables)
    finally:
        if recording is not None:
            recording.close()
    print(tables)
    _write_outputs(args, results, tables, models, extra)
    return INTERRUPTED_EXIT if interrupted else 0
