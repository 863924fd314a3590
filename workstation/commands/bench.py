"""``tfm-workstation bench``: how fast one control step runs on this machine.

    tfm-workstation bench                       # default model (or random weights), fastest backend
    tfm-workstation bench --backend onnxruntime --steps 100 --json bench.json
    tfm-workstation bench --model runs/m1 --precision f32
    tfm-workstation bench --fingers 1,2,4,8 --json bench.json   # and a fleet's cost curve

Times the TFM control step, the TFM rollout, the CLM, the frame-to-command path (the
d-FPC the control stack builds for the folder, from JPEG TactileFrame bytes to the
encoded YawCommand), d-FPC's drift-head prediction when the folder has one, and the eager
PyTorch baseline (workstation/bench.py). Prints a table and, with ``--json FILE``, writes
the fields docs/models.md lists plus the precision, the CPU and the model it ran.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from workstation.models import model_folder

# The same tuples as workstation.models.inference's, repeated so that --help does not import torch.
BACKENDS = ("auto", "eager", "openvino", "onnxruntime")
PRECISIONS = ("default", "f32", "bf16")


def main(cfg: Any, json_path: Path | None) -> int:
    from workstation.bench import print_table, run_bench
    from workstation.models.folder import ModelFolderError
    from workstation.models.inference import InferenceError

    try:
        result = run_bench(cfg)
    except (ModelFolderError, InferenceError) as exc:
        print(f"tfm-workstation bench: {exc}", file=sys.stderr)
        return 2
    print_table(result)
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(result, indent=2) + "\n")
    return 0


def _fingers(text: str | None) -> tuple[int, ...]:
    if text is None:
        return ()
    try:
        return tuple(int(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise ValueError(f"--fingers takes comma-separated counts such as 1,2,4,8, got {text!r}") from None


def _run(args: argparse.Namespace) -> int:
    from workstation.bench import BenchConfig

    try:
        cfg = BenchConfig(model_dir=args.model, backend=args.backend, precision=args.precision,
                          threads=args.threads, steps=args.steps, eager_steps=args.eager_steps,
                          duration_s=args.duration_s, cache_dir=args.cache_dir, seed=args.seed,
                          fleet=_fingers(args.fingers))
    except ValueError as exc:
        print(f"tfm-workstation bench: {exc}", file=sys.stderr)
        return 2
    return main(cfg, args.json)


EXAMPLE = "tfm-workstation bench --json runs/bench.json"


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser("bench", help="latency of the control step and the frame-to-command path",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=model_folder, default=None,
                   help="model folder or shipped name (default, small-tfm); default: the shipped default, "
                        "else random weights")
    p.add_argument("--backend", choices=BACKENDS, default="auto")
    p.add_argument("--precision", choices=PRECISIONS, default="default",
                   help="default = the backend's own choice (OpenVINO: bf16 on AMX CPUs)")
    p.add_argument("--threads", type=int, default=0, help="inference threads (0 = all cores)")
    p.add_argument("--steps", type=int, default=150, help="timed iterations of each measurement")
    p.add_argument("--eager-steps", type=int, default=8, help="timed eager baseline steps")
    p.add_argument("--duration-s", type=float, default=8.0, help="soft bound on the timed part")
    p.add_argument("--cache-dir", type=Path, default=None, help="exported-model cache directory")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fingers", default=None, metavar="N,N,...",
                   help="also the fleet's cost curve for these finger counts: batched against "
                        "independent loops per finger (docs/fleet.md)")
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="write the results as JSON")
    p.set_defaults(func=_run)
