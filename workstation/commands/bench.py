"""``tfm-workstation bench``: how fast one control step runs on this machine.

    tfm-workstation bench                       # default model (or random weights), fastest backend
    tfm-workstation bench --backend onnxruntime --steps 100 --json bench.json
    tfm-workstation bench --model runs/m1 --precision f32

Measures, in one run and on the same inputs: the control step (TFM rollout over the
context and horizon + CLM on the predicted frames and on the current frame, one call),
the TFM rollout alone, the CLM on h + 1 frames, the whole path from the JPEG
TactileFrame bytes the edge sends to the encoded YawCommand (decode, preprocess,
contact detection, CLM, TFM + CLM, d-FPC law, encode), and the eager PyTorch baseline.
With a model folder that has a drift head, also d-FPC's step as the shipped d-FPC runs it
(``drift_step_ms``: the CLM on the current frame + the drift head, eager PyTorch).
Prints a table and, with ``--json FILE``, writes the fields fixed in DESIGN.md plus the
precision, the CPU and the model it ran. Median (p50) and p99; p99 is set beside the
scheduler's own floor (the overshoot of a bare 16.6 ms sleep, measured in the same run).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

log = logging.getLogger(__name__)

# The same tuples as workstation.inference's, repeated so that --help does not import torch.
BACKENDS = ("auto", "eager", "openvino", "onnxruntime")
PRECISIONS = ("default", "f32", "bf16")


@dataclass(frozen=True)
class BenchConfig:
    model_dir: Path | None = None  # None: workstation/models/default/ if present, else random weights
    backend: str = "auto"  # auto | openvino | onnxruntime | eager
    precision: str = "default"  # default (the backend's choice: bf16 on AMX CPUs) | f32 | bf16
    threads: int = 0  # CPU threads for inference; 0 = every core this process may use
    steps: int = 150  # timed iterations of each fast-path measurement (fewer if duration_s runs out)
    eager_steps: int = 8  # timed eager baseline steps (~170 ms each here)
    duration_s: float = 8.0  # soft bound on the timed part of the run
    floor_samples: int = 30  # 16.6 ms sleeps measuring the scheduler's own jitter
    cache_dir: Path | None = None  # exported-model cache; None = $TFM_CACHE_DIR or ~/.cache/tactile-pushing
    seed: int = 0  # synthetic frames and random weights
    carry_state: bool = False  # carry the ConvLSTM state across steps (changes the method; off by default)

    def __post_init__(self) -> None:
        if self.steps < 1 or self.eager_steps < 1 or self.floor_samples < 0:
            raise ValueError("steps and eager_steps must be >= 1, floor_samples >= 0")
        if self.threads < 0:
            raise ValueError(f"threads must be >= 0, got {self.threads}")
        if not self.duration_s > 0:
            raise ValueError(f"duration_s must be > 0, got {self.duration_s}")


def summary(samples_ms: list[float]) -> dict[str, float]:
    a = np.asarray(samples_ms, float)
    return {"p50": round(float(np.percentile(a, 50)), 3), "p90": round(float(np.percentile(a, 90)), 3),
            "p99": round(float(np.percentile(a, 99)), 3), "mean": round(float(a.mean()), 3), "n": int(a.size)}


def cpu_description() -> str:
    name = platform.processor() or platform.machine()
    flags: set[str] = set()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    name = line.split(":", 1)[1].strip()
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    break
    except OSError:
        pass
    isa = [f for f in ("avx512f", "avx512_bf16", "amx_bf16", "amx_int8") if f in flags]
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return f"{name}, {cores} cores" + (f" ({' '.join(isa)})" if isa else "")


def _synthetic_jpeg_stream(n_free: int, n_contact: int, seed: int) -> list[bytes]:
    """TactileFrame bytes as the edge would send them: rendered membrane, free then pressed."""
    from protocol.images import encode_image
    from protocol.messages import TactileFrame
    from workstation.geometry import FINGER_LENGTH_M
    from workstation.sim.renderer import MembraneContact, TactileRenderer

    renderer = TactileRenderer(seed=seed)
    out = []
    t0 = time.time_ns()
    for i in range(n_free + n_contact):
        if i < n_free:
            contacts: list[MembraneContact] = []
        else:
            k = i - n_free
            s = 0.45 + 0.2 * k / max(1, n_contact - 1)  # the stem drifts towards the tip
            contacts = [MembraneContact(point_F=np.array([s * FINGER_LENGTH_M, 0.008 * (1 - 0.8 * s), 0.0]),
                                        normal_force_n=0.6, shear_F=np.zeros(3))]
        img = renderer.render(contacts, frame_index=i)
        data = encode_image(img, "jpeg", 90)
        stamp = t0 + i * 16_666_667
        out.append(TactileFrame("finger0", i, stamp, stamp, stamp, "jpeg", img.shape[1], img.shape[0],
                                data).encode())
    return out


def _frame_to_command(bundle: Any, predictor: Any) -> tuple[Callable[[bytes], bytes], str, Callable[[], int]]:
    """The live path from frame bytes to command bytes; returns it, its description, and a counter
    of steps where the d-FPC law ran on a prediction."""
    from protocol import decode_as
    from protocol.clock import wall_ns
    from protocol.images import frame_image
    from protocol.messages import TactileFrame, YawCommand
    from workstation.models.preprocess import to_model_image

    pose = np.zeros(6)
    try:
        from workstation.control.config import ControllerConfig
        from workstation.control.loop import ControlLoop, FrameInput, LoopConfig, ModelSHat
    except ImportError as exc:  # the controller package is built separately
        log.warning("workstation.control unavailable (%s): timing the path without the control law", exc)
        cfg = bundle.tfm_config
        window: list[npt.NDArray[np.float32]] = []
        poses = bundle.scaler.transform(np.zeros((cfg.window, cfg.pose_dim)))

        def path_no_law(data: bytes) -> bytes:
            msg = decode_as(TactileFrame, data)
            x = to_model_image(frame_image(msg))
            window.append(x)
            del window[:-cfg.context]
            s = 0.5
            if len(window) == cfg.context:
                s = predictor.step(np.stack(window), poses, window[0]).s_now
            return YawCommand("panda0", msg.seq, wall_ns(), 0.0, float(np.clip(s, 0, 1)), 50.0, msg.seq,
                              msg.capture_wall_ns).encode()

        return path_no_law, ("decode -> JPEG -> to_model_image -> Predictor.step -> YawCommand.encode "
                             "(no control law: workstation.control not importable)"), lambda: 0

    loop = ControlLoop(ControllerConfig(kind="dfpc", max_frame_age_ms=1e9), locator=predictor,
                       s_hat_predictor=ModelSHat(predictor, bundle.scaler),
                       loop_config=LoopConfig(context=bundle.tfm_config.context,
                                              horizon=bundle.tfm_config.horizon))
    predicted = [0]

    def path(data: bytes) -> bytes:
        msg = decode_as(TactileFrame, data)
        x = to_model_image(frame_image(msg))
        result = loop.step(FrameInput(msg.seq, msg.capture_wall_ns, x, pose), now_ns=msg.capture_wall_ns)
        if result.s_hat:
            predicted[0] += 1
        return YawCommand("panda0", msg.seq, wall_ns(), result.yaw_rate_rad_s, result.pivot,
                          result.valid_for_ms, msg.seq, msg.capture_wall_ns).encode()

    return path, ("protocol.decode -> JPEG decode -> to_model_image -> ControlLoop(dfpc).step (contact, "
                  "CLM on the frame, TFM rollout, CLM on the predictions, d-FPC law, limits) -> "
                  "YawCommand.encode"), lambda: predicted[0]


def run_bench(cfg: BenchConfig) -> dict[str, Any]:
    import torch

    from protocol import decode_as
    from protocol.images import frame_image
    from protocol.messages import TactileFrame
    from workstation.inference import EagerPredictor, ExportedPredictor, default_threads, make_predictor
    from workstation.models.folder import DEFAULT_MODEL_DIR, MANIFEST, load_model_folder, random_bundle
    from workstation.models.preprocess import to_model_image

    if cfg.model_dir is not None:
        bundle = load_model_folder(cfg.model_dir)
        model_desc = str(cfg.model_dir)
    elif (DEFAULT_MODEL_DIR / MANIFEST).is_file():
        bundle = load_model_folder(DEFAULT_MODEL_DIR)
        model_desc = f"default ({DEFAULT_MODEL_DIR})"
    else:
        bundle = random_bundle(cfg.seed)
        model_desc = "random weights (no model given and no workstation/models/default/): timing only"
    threads = cfg.threads or default_threads()
    load_before = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    t0 = time.perf_counter()
    predictor = make_predictor(bundle, cfg.backend, precision=cfg.precision, threads=threads,
                               cache_dir=cfg.cache_dir, carry_state=cfg.carry_state)
    warm_up = getattr(predictor, "warm_up", None)
    if warm_up is not None:
        warm_up()  # export + compile now, not inside the first timed step
    setup_s = time.perf_counter() - t0
    tcfg = bundle.tfm_config
    c, h = tcfg.context, tcfg.horizon

    stream = _synthetic_jpeg_stream(8, 40, cfg.seed)
    images = np.stack([to_model_image(frame_image(decode_as(TactileFrame, d))) for d in stream])
    rng = np.random.default_rng(cfg.seed)
    poses_all = bundle.scaler.transform(rng.uniform(-0.05, 0.05, (len(stream) + c + h, tcfg.pose_dim)))
    reference = images[:5].mean(axis=0).astype(np.float32)

    def window(i: int) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        j = i % (len(images) - c)
        return images[j:j + c], poses_all[j:j + c + h]

    # The frame-to-command path gets its own predictor: it sees a different frame stream, and
    # sharing one would thrash the context-encoding cache (and break carry_state's continuity).
    # It runs on the same compiled graphs (``sibling``): the live controller has one set.
    f2c_predictor: Any
    if isinstance(predictor, ExportedPredictor):
        f2c_predictor = predictor.sibling()
    else:
        f2c_predictor = make_predictor(bundle, predictor.backend, precision=cfg.precision, threads=threads,
                                       cache_dir=cfg.cache_dir, carry_state=cfg.carry_state)
    f2c, f2c_desc, predicted = _frame_to_command(bundle, f2c_predictor)
    free = 8
    for data in stream[:free]:  # no-contact frames: the controller's reference
        f2c(data)
    for i in range(5):  # warm-up: first calls allocate and tune
        fr, po = window(i)
        predictor.step(fr, po, reference)
        f2c(stream[free + i % (len(stream) - free)])

    drift_step: Any = None
    if bundle.drift is not None:
        from workstation.control.loop import ModelSHat, PredictionRequest

        drift_s_hat = ModelSHat(predictor, bundle.scaler, bundle.drift)

        def drift_step(fr: npt.NDArray[np.float32], po: npt.NDArray[np.float32]) -> None:
            # The drift path reads no poses (these are already scaled; the TFM path rescales).
            drift_s_hat(PredictionRequest(fr, np.asarray(po, np.float64), reference, None, 1 / 60, 0))

        drift_step(*window(0))  # warm-up
    step_ms: list[float] = []
    drift_ms: list[float] = []
    tfm_ms: list[float] = []
    clm_ms: list[float] = []
    f2c_ms: list[float] = []
    step_cpu_ms: list[float] = []
    fast_deadline = time.perf_counter() + 0.6 * cfg.duration_s
    clm_frames = images[:h + 1]
    for i in range(cfg.steps):
        fr, po = window(i + 5)
        cpu = time.process_time()
        a = time.perf_counter()
        predictor.step(fr, po, reference)
        b = time.perf_counter()
        step_cpu_ms.append((time.process_time() - cpu) * 1e3)
        predictor.predict(fr, po)
        d = time.perf_counter()
        predictor.locate(clm_frames, reference)
        e = time.perf_counter()
        f2c(stream[free + (i + 5) % (len(stream) - free)])
        f = time.perf_counter()
        if drift_step is not None:
            drift_step(fr, po)
            drift_ms.append((time.perf_counter() - f) * 1e3)
        step_ms.append((b - a) * 1e3)
        tfm_ms.append((d - b) * 1e3)
        clm_ms.append((e - d) * 1e3)
        f2c_ms.append((f - e) * 1e3)
        if f > fast_deadline and i >= 10:
            break

    eager = predictor if isinstance(predictor, EagerPredictor) else EagerPredictor(bundle, threads)
    eager_ms: list[float] = []
    eager_deadline = time.perf_counter() + 0.3 * cfg.duration_s
    fr, po = window(0)
    eager.step(fr, po, reference)
    for i in range(cfg.eager_steps):
        fr, po = window(i)
        a = time.perf_counter()
        eager.step(fr, po, reference)
        eager_ms.append((time.perf_counter() - a) * 1e3)
        if time.perf_counter() > eager_deadline and i >= 2:
            break

    floor_ms = []
    for _ in range(cfg.floor_samples):
        a = time.perf_counter()
        time.sleep(1 / 60)
        floor_ms.append((time.perf_counter() - a) * 1e3 - 1e3 / 60)

    result: dict[str, Any] = {
        "control_step_ms": summary(step_ms),
        "tfm_ms": summary(tfm_ms),
        "clm_ms": summary(clm_ms),
        "frame_to_command_ms": summary(f2c_ms),
        "baseline_eager_step_ms": summary(eager_ms),
        "drift_step_ms": summary(drift_ms) if drift_ms else None,
        # CPU time this process spent per control step (all its threads): on a machine that
        # other processes keep busy, wall time stretches but this does not (much), so with
        # --threads 1 it estimates the step's wall time on an idle machine.
        "control_step_cpu_ms": summary(step_cpu_ms),
        "backend": predictor.backend,
        "threads": int(threads),
        "precision": predictor.precision,
        "carry_state": cfg.carry_state,
        "cpu": cpu_description(),
        "model": model_desc,
        "context": c,
        "horizon": h,
        "tfm_iterations_per_step": c + h - 1,
        "clm_frames_per_step": h + 1,
        "speedup_vs_eager": round(statistics.median(eager_ms) / statistics.median(step_ms), 2),
        "frame_to_command_path": f2c_desc,
        "frame_to_command_steps_with_prediction": predicted(),
        "context_cache": {"hits": getattr(getattr(predictor, "cache", None), "hits", None),
                          "misses": getattr(getattr(predictor, "cache", None), "misses", None)},
        "carry_state_resets": getattr(predictor, "resets", None) if cfg.carry_state else None,
        "timer_floor_ms": summary(floor_ms) if floor_ms else None,
        "setup_s": round(setup_s, 2),
        # Other processes on the same cores stretch every figure: the 1-minute load average
        # before and after says how busy the machine was (2.0 = both of 2 cores busy).
        "load_average_1min": [load_before, os.getloadavg()[0] if hasattr(os, "getloadavg") else None],
        "versions": {"torch": torch.__version__, "python": platform.python_version(),
                     **_backend_versions()},
    }
    return result


def _backend_versions() -> dict[str, str]:
    out = {}
    for name in ("openvino", "onnxruntime"):
        try:
            module = __import__(name)
            out[name] = str(getattr(module, "__version__", "?"))
        except ImportError:
            pass
    return out


def _print_table(r: dict[str, Any]) -> None:
    print(f"model: {r['model']}")
    print(f"backend {r['backend']} precision {r['precision']} threads {r['threads']} on {r['cpu']}")
    print(f"{'':24s} {'p50 ms':>9s} {'p90 ms':>9s} {'p99 ms':>9s} {'n':>5s}")
    for key in ("control_step_ms", "tfm_ms", "clm_ms", "frame_to_command_ms", "drift_step_ms",
                "baseline_eager_step_ms", "control_step_cpu_ms", "timer_floor_ms"):
        s = r.get(key)
        if s:
            print(f"{key:24s} {s['p50']:9.2f} {s['p90']:9.2f} {s['p99']:9.2f} {s['n']:5d}")
    print(f"load average (1 min) before/after: {r['load_average_1min']}")
    print(f"speed-up over eager: {r['speedup_vs_eager']}x; frame-to-command: {r['frame_to_command_path']}")


def main(cfg: BenchConfig, json_path: Path | None) -> int:
    from workstation.inference import InferenceError
    from workstation.models.folder import ModelFolderError

    try:
        result = run_bench(cfg)
    except (ModelFolderError, InferenceError) as exc:
        print(f"tfm-workstation bench: {exc}", file=sys.stderr)
        return 2
    _print_table(result)
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(result, indent=2) + "\n")
    return 0


def _run(args: argparse.Namespace) -> int:
    try:
        cfg = BenchConfig(model_dir=args.model, backend=args.backend, precision=args.precision,
                          threads=args.threads, steps=args.steps, eager_steps=args.eager_steps,
                          duration_s=args.duration_s, cache_dir=args.cache_dir, seed=args.seed,
                          carry_state=args.carry_state)
    except ValueError as exc:
        print(f"tfm-workstation bench: {exc}", file=sys.stderr)
        return 2
    return main(cfg, args.json)


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser("bench", help="latency of the control step and the frame-to-command path",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path, default=None,
                   help="model folder (default: workstation/models/default/, else random weights)")
    p.add_argument("--backend", choices=BACKENDS, default="auto")
    p.add_argument("--precision", choices=PRECISIONS, default="default",
                   help="default = the backend's own choice (OpenVINO: bf16 on AMX CPUs)")
    p.add_argument("--threads", type=int, default=0, help="inference threads (0 = all cores)")
    p.add_argument("--steps", type=int, default=150, help="timed iterations of each measurement")
    p.add_argument("--eager-steps", type=int, default=8, help="timed eager baseline steps")
    p.add_argument("--duration-s", type=float, default=8.0, help="soft bound on the timed part")
    p.add_argument("--cache-dir", type=Path, default=None, help="exported-model cache directory")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--carry-state", action="store_true",
                   help="carry the ConvLSTM state across steps: faster, but not the thesis's method")
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="write the results as JSON")
    p.set_defaults(func=_run)
