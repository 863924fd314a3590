"""``tfm-workstation demo``: the main job on the embedded default, end to end over Zenoh.

    tfm-workstation demo                       # writes runs/demo/demo.rrd, prints the comparison
    tfm-workstation demo --rerun spawn         # and shows it live in the Rerun viewer
    tfm-workstation demo --rerun serve --out runs/demo --port 7450
    tfm-workstation demo --rerun save:runs/demo.rrd --controllers pd --zones 1 --pushes 1
    tfm-workstation demo --fingers 4           # a fleet: 4 fingers on 4 sim robots, a table each

Starts the sim bridge (realtime clock), ``finger-edge run --source sim`` and
``tfm-workstation run --controller ...`` as separate processes on loopback, runs
pushes with each controller on the same scenes, prints the comparison table
(thesis Table 6.1 layout), writes demo.rrd (plus run-<controller>.rrd from each
controller, demo.json, and every child's log in demo-logs/), and ends every child
by its pid with SIGTERM. Ends by itself in well under five minutes.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from protocol.settings import ConfigError
from workstation.models import model_folder

EXAMPLE = "tfm-workstation demo --zones 1,2 --out runs/demo"


def add_parser(sub: Any) -> None:
    p = sub.add_parser("demo", help="the whole system on the simulated world (bridge + finger + controller)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rerun", metavar="SPEC", help="spawn | serve[:PORT] | save:FILE (demo.rrd is always "
                                                   "written: to FILE with save:, else into --out)")
    p.add_argument("--out", type=Path, default=Path("runs/demo"), metavar="DIR",
                   help="where demo.rrd, demo.json, run-*.rrd and demo-logs/ go (default runs/demo, "
                        "git-ignored)")
    p.add_argument("--port", type=int, default=7447,
                   help="Zenoh rendezvous port on 127.0.0.1 (default 7447)")
    p.add_argument("--controllers", default="open-loop,pd,dfpc", help="comma-separated (default all three)")
    p.add_argument("--zones", default="1,2", help="initial contact zones, comma-separated (default 1,2)")
    p.add_argument("--pushes", type=int, default=1, help="pushes per controller and zone (default 1)")
    p.add_argument("--fingers", type=int, default=1, metavar="N",
                   help="a fleet: N finger-robot pairs (finger0/panda0 ...), one sim bridge and one "
                        "finger agent each, one controller for all; a table per finger (default 1)")
    p.add_argument("--scene", choices=("single", "cluster"), default="single")
    p.add_argument("--seed", type=int, default=7, help="scene seed of the first push of each bridge")
    p.add_argument("--model", type=model_folder, metavar="DIR",
                   help="model folder or shipped name (default, small-tfm); default: the shipped default")
    p.add_argument("--backend", default="auto", choices=("auto", "eager", "openvino", "onnxruntime"),
                   help="the controller's inference path (default auto)")
    p.add_argument("--config", type=Path, metavar="FILE",
                   help="TOML with [controller]/[contact] keys laid over the gains the model folder "
                        "ships (its controller.toml; docs/controller.md)")
    p.add_argument("--timeout-s", type=float, default=None,
                   help="the whole demo's bound (default 280, and 280 per finger for a fleet)")
    p.add_argument("--no-run-rrd", action="store_true", help="controllers do not save their own .rrd")
    p.set_defaults(func=main, config_tables=("controller", "contact"))


def main(args: argparse.Namespace) -> int:
    from workstation.demo.demo import DemoConfig, run_demo

    controllers = tuple(c.strip() for c in args.controllers.split(",") if c.strip())
    try:
        zones = tuple(int(z) for z in args.zones.split(",") if z.strip())
    except ValueError:
        raise ConfigError(f"--zones takes comma-separated 1,2,3, got {args.zones!r}") from None
    out: Path = args.out
    extra: tuple[str, ...] = ()
    rerun = args.rerun or ""
    if rerun.startswith("save:"):
        target = Path(rerun[5:])
        if not rerun[5:]:
            raise ConfigError("--rerun save needs a file: save:demo.rrd")
        out = target.parent if str(target.parent) else out
    elif rerun == "spawn" or rerun.startswith("serve"):
        extra = (rerun,)
    elif rerun and rerun != "none":
        raise ConfigError(f"--rerun must be spawn, serve[:PORT] or save:FILE, got {rerun!r}")
    timeout_s = args.timeout_s if args.timeout_s is not None else 280.0 * max(1, args.fingers)
    try:
        cfg = DemoConfig(port=args.port, controllers=controllers, zones=zones, pushes=args.pushes,
                         fingers=args.fingers,
                         scene=args.scene, seed=args.seed, model=args.model, backend=args.backend,
                         controller_config=args.config, out_dir=out, rerun=extra,
                         run_rrd=not args.no_run_rrd, total_timeout_s=timeout_s)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    rc = run_demo(cfg)
    if rerun.startswith("save:"):
        target = Path(rerun[5:])
        produced = cfg.out_dir / "demo.rrd"
        if produced.resolve() != target.resolve() and produced.exists():
            produced.replace(target)
    return rc
