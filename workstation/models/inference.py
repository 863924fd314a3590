"""Inference at sensor rate: the TFM rollout, the CLM and the drift head, eager (reference) or
exported (fast). This is the one seam between the control loop and torch: nothing in
``workstation/control`` runs a model any other way.

One TFM control step = the TFM rollout over the context and the horizon, the CLM on the
h predicted frames, and the CLM on the current frame (the newest context frame):

    pred, s_pred, s_now = predictor.step(frames (c,3,64,64), poses (c+h,6) scaled, reference (3,64,64))

With a drift head in the model folder (what the shipped d-FPC reads), its h predicted drifts
s_{t+k} - s_t from the same context frames:

    drift = predictor.drift(frames (c,3,64,64), reference (3,64,64))   # (h,)

Backends:

- ``eager``: the PyTorch modules as they are; the reference every other path is tested against.
- ``openvino``: the models exported with ``torch.onnx.export(..., dynamo=True)`` to ONNX and
  compiled by OpenVINO for the CPU at its default precision, which is bf16 on a CPU with
  AMX (fp32 elsewhere; ``precision="f32"`` forces fp32). Fastest here: see docs/models.md.
- ``onnxruntime``: the same ONNX files on onnxruntime's CPU provider, fp32.
- ``auto``: openvino if it imports, else onnxruntime, else eager.

The exported graphs compute the same function as ``TFM.forward`` but are arranged for
speed, without changing what is computed:

- the rollout is one static-shape graph (batch 1, the c + h - 1 = 14 iterations unrolled;
  a window of c + h frames needs no 15th iteration), fused with the CLM on the predictions
  and on the current frame, so one control step is one call;
- the encoder outputs of the context frames are cached across control steps, keyed by the
  frames' contents: the c - 1 older context frames are the same images the previous step
  encoded, so a step encodes only the newest frame (cache misses, e.g. the first step or a
  skipped frame, are encoded by a separate encoder graph, giving the same values).

Measured, these exact rearrangements buy little (OpenVINO already drops a naive graph's dead
iterations; the two ConvLSTM convolutions are the cost): see docs/models.md.

Each graph is exported and compiled on first use (``warm_up()`` does it up front); files are
cached under ``$TFM_CACHE_DIR`` (default ``~/.cache/tactile-pushing``), keyed by the weights'
digest and this module's export format, never in the repository; each graph is run only when
the binding beside it (``<graph>.onnx.json``) names the bundle's weights and matches the file,
else it is exported again.
"""

from __future__ import annotations

import contextlib
import copy
import fcntl
import hashlib
import io
import itertools
import json
import logging
import os
import time
import warnings
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor, nn

from workstation.models.drift import DriftHead
from workstation.models.folder import ModelBundle
from workstation.models.tfm import TFM, TFMConfig

log = logging.getLogger(__name__)

BACKENDS = ("auto", "eager", "openvino", "onnxruntime")
PRECISIONS = ("default", "f32", "bf16")
EXPORT_FORMAT = 4  # bump when the exported graphs change, so stale caches are not reused

F32 = npt.NDArray[np.float32]


class InferenceError(RuntimeError):
    """A backend cannot be used (not installed, export failed) or inputs are malformed."""


@dataclass(frozen=True)
class StepResult:
    pred: F32  # (h, 3, H, W) predicted frames c .. c+h-1, in [0, 1]
    s_pred: F32  # (h,) CLM stem location on each predicted frame, in [0, 1]
    s_now: float  # CLM stem location on the current (newest context) frame


class Predictor(Protocol):
    backend: str  # "eager" | "openvino" | "onnxruntime"
    precision: str  # what the arithmetic actually ran in: "f32" | "bf16"
    threads: int  # CPU threads the backend was given

    def predict(self, frames: F32, poses: F32) -> F32: ...
    def locate(self, frames: F32, reference: F32) -> F32: ...
    def step(self, frames: F32, poses: F32, reference: F32) -> StepResult: ...
    def drift(self, frames: F32, reference: F32) -> F32: ...
    def warm_up(self, graphs: Sequence[str] | None = None) -> None:
        """Export and compile ``graphs`` (default: all) now, not in the first step that needs them."""


def default_threads() -> int:
    """All cores this process may use: the predictor owns the CPU while it runs."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def default_cache_dir() -> Path:
    env = os.environ.get("TFM_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "tactile-pushing"


def _check_inputs(bundle: ModelBundle, frames: Any, poses: Any | None) -> tuple[F32, F32 | None]:
    cfg = bundle.tfm_config
    img = (cfg.image_channels, cfg.image_size, cfg.image_size)
    f = np.ascontiguousarray(frames, dtype=np.float32)
    if f.shape != (cfg.context, *img):
        raise InferenceError(f"frames must be {(cfg.context, *img)}, got {f.shape}")
    if poses is None:
        return f, None
    p = np.ascontiguousarray(poses, dtype=np.float32)
    if p.shape != (cfg.window, cfg.pose_dim):
        raise InferenceError(f"poses must be {(cfg.window, cfg.pose_dim)}, got {p.shape}")
    if not (np.isfinite(f).all() and np.isfinite(p).all()):
        raise InferenceError("frames or poses contain NaN or infinite values")
    return f, p


def _check_images(bundle: ModelBundle, images: Any, name: str, batched: bool) -> F32:
    cfg = bundle.clm_config
    img = (cfg.image_channels, cfg.image_size, cfg.image_size)
    a = np.ascontiguousarray(images, dtype=np.float32)
    if (batched and (a.ndim != 4 or a.shape[1:] != img)) or (not batched and a.shape != img):
        raise InferenceError(f"{name} must be {('N', *img) if batched else img}, got {a.shape}")
    return a


# --- eager reference ----------------------------------------------------------------------


class EagerPredictor:
    """The PyTorch modules in fp32: slow, and the definition of right."""

    backend = "eager"
    precision = "f32"

    def warm_up(self, graphs: Sequence[str] | None = None) -> None:
        """Nothing to export or compile: the modules run as they are."""

    def __init__(self, bundle: ModelBundle, threads: int | None = None) -> None:
        self.bundle = bundle
        self.threads = threads or default_threads()
        torch.set_num_threads(self.threads)
        self._tfm = bundle.tfm.eval()
        self._clm = bundle.clm.eval()

    def predict(self, frames: F32, poses: F32) -> F32:
        f, p = _check_inputs(self.bundle, frames, poses)
        assert p is not None
        with torch.inference_mode():
            out = self._tfm(torch.from_numpy(f)[None], torch.from_numpy(p)[None])  # (1, h, 3, H, W)
        return out[0].numpy()

    def locate(self, frames: F32, reference: F32) -> F32:
        fr = _check_images(self.bundle, frames, "frames", batched=True)
        ref = _check_images(self.bundle, reference, "reference", batched=False)
        with torch.inference_mode():
            return self._clm(torch.from_numpy(fr - ref[None])).numpy()

    def step(self, frames: F32, poses: F32, reference: F32) -> StepResult:
        pred = self.predict(frames, poses)
        s = self.locate(np.concatenate([frames[-1:], pred]), reference)
        return StepResult(pred=pred, s_pred=s[1:], s_now=float(s[0]))

    def drift(self, frames: F32, reference: F32) -> F32:
        head = _drift_head(self.bundle)
        f, _ = _check_inputs(self.bundle, frames, None)
        ref = _check_images(self.bundle, reference, "reference", batched=False)
        with torch.inference_mode():
            return head.drift(torch.from_numpy(f)[None], torch.from_numpy(ref)[None])[0].numpy()


def _drift_head(bundle: ModelBundle) -> DriftHead:
    if bundle.drift is None:
        raise InferenceError("this model folder has no drift head (train one: tfm-workstation train drift)")
    return bundle.drift


def _drift_key(bundle: ModelBundle) -> str:
    """The drift graph's cache key: the drift head's own weights (the folder's digest leaves them
    out, so that retraining the head does not re-export the TFM's graphs)."""
    if bundle.drift_digest:
        return bundle.drift_digest[:16]
    h = hashlib.sha256()
    for key, tensor in sorted(_drift_head(bundle).state_dict().items()):
        h.update(key.encode())
        h.update(tensor.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


# --- graphs for export --------------------------------------------------------------------


class _EncoderGraph(nn.Module):
    """One frame in [0, 1] -> its TFM encoding; fills the context cache on a miss."""

    def __init__(self, tfm: TFM) -> None:
        super().__init__()
        self.tfm = tfm

    def forward(self, frame: Tensor) -> Tensor:
        return self.tfm.encode(frame * 2.0 - 1.0)  # (1, 3, H, W) -> (1, 128, S, S)


def _rollout(tfm: TFM, enc_old: Tensor, x_last01: Tensor, poses: Tensor,
             x_base01: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """TFM.forward for batch 1 with the older context frames given as encodings.

    enc_old (c-1, 128, S, S), x_last01 (1, 3, H, W) in [0, 1], poses (c+h, 6), x_base01 (1, 3,
    H, W): what the first prediction changes (the context mean, ``denoise`` models only)
    -> encoding of x_last (1, 128, S, S), predictions (h, 3, H, W) in [0, 1].
    """
    cfg = tfm.config
    c, h = cfg.context, cfg.horizon
    x_last = x_last01 * 2.0 - 1.0  # (1, 3, H, W) in [-1, 1]
    z_last = tfm.encode(x_last)  # (1, 128, S, S)
    state = None
    for t in range(c - 1):
        _, state = tfm.recur(enc_old[t:t + 1], poses[t:t + 1], poses[t + 1:t + 2], state)
    h2, state = tfm.recur(z_last, poses[c - 1:c], poses[c:c + 1], state)
    prev = tfm.decode(h2, x_last if x_base01 is None else x_base01 * 2.0 - 1.0)  # (1, 3, H, W) in [-1, 1]
    outputs = [prev]
    for t in range(c, c + h - 1):
        h2, state = tfm.recur(tfm.encode(prev), poses[t:t + 1], poses[t + 1:t + 2], state)
        prev = tfm.decode(h2, prev)
        outputs.append(prev)
    pred = (tfm.emit(torch.cat(outputs, dim=0)) + 1.0) * 0.5  # (h, 3, H, W) in [0, 1]
    return z_last, pred


class _RolloutGraph(nn.Module):
    def __init__(self, tfm: TFM) -> None:
        super().__init__()
        self.tfm = tfm

    def forward(self, enc_old: Tensor, x_last: Tensor, poses: Tensor,
                x_base: Tensor | None = None) -> tuple[Tensor, Tensor]:
        return _rollout(self.tfm, enc_old, x_last, poses, x_base)


class _StepGraph(nn.Module):
    """Rollout + CLM on (current frame, h predictions): one control step in one call."""

    def __init__(self, tfm: TFM, clm: nn.Module) -> None:
        super().__init__()
        self.tfm, self.clm = tfm, clm

    def forward(self, enc_old: Tensor, x_last: Tensor, poses: Tensor,
                reference: Tensor, x_base: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        z_last, pred = _rollout(self.tfm, enc_old, x_last, poses, x_base)
        diff = torch.cat([x_last, pred], dim=0) - reference  # (1+h, 3, H, W)
        return z_last, pred, self.clm(diff)  # s (1+h,): s_now, then s_pred


class _CLMGraph(nn.Module):
    def __init__(self, clm: nn.Module) -> None:
        super().__init__()
        self.clm = clm

    def forward(self, frames: Tensor, reference: Tensor) -> Tensor:
        return self.clm(frames - reference)  # (N, 3, H, W) -> (N,)


class _DriftGraph(nn.Module):
    """The drift head on one window: (c, 3, H, W) context frames, (3, H, W) reference -> (h,)."""

    def __init__(self, head: DriftHead) -> None:
        super().__init__()
        self.head = head

    def forward(self, frames: Tensor, reference: Tensor) -> Tensor:
        return self.head.drift(frames[None], reference[None])[0]


def _rollout_batched(tfm: TFM, enc_old: Tensor, x_last01: Tensor, poses: Tensor,
                     x_base01: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """:func:`_rollout` for B windows at once (fingers of a fleet): the same function per window.

    enc_old (B, c-1, 128, S, S), x_last01 (B, 3, H, W), poses (B, c+h, 6), x_base01 (B, 3, H, W)
    or None -> z_last (B, 128, S, S), pred (B, h, 3, H, W) in [0, 1].
    """
    cfg = tfm.config
    c, h = cfg.context, cfg.horizon
    x_last = x_last01 * 2.0 - 1.0
    z_last = tfm.encode(x_last)
    state = None
    for t in range(c - 1):
        _, state = tfm.recur(enc_old[:, t], poses[:, t], poses[:, t + 1], state)
    h2, state = tfm.recur(z_last, poses[:, c - 1], poses[:, c], state)
    prev = tfm.decode(h2, x_last if x_base01 is None else x_base01 * 2.0 - 1.0)
    outputs = [prev]
    for t in range(c, c + h - 1):
        h2, state = tfm.recur(tfm.encode(prev), poses[:, t], poses[:, t + 1], state)
        prev = tfm.decode(h2, prev)
        outputs.append(prev)
    return z_last, (tfm.emit(torch.stack(outputs, dim=1)) + 1.0) * 0.5


class _StepBatchGraph(nn.Module):
    """B control steps in one call: rollout + CLM on (current frame, h predictions) per window."""

    def __init__(self, tfm: TFM, clm: nn.Module) -> None:
        super().__init__()
        self.tfm, self.clm = tfm, clm

    def forward(self, enc_old: Tensor, x_last: Tensor, poses: Tensor,
                reference: Tensor, x_base: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        z_last, pred = _rollout_batched(self.tfm, enc_old, x_last, poses, x_base)
        frames = torch.cat([x_last[:, None], pred], dim=1)  # (B, 1+h, 3, H, W)
        diff = (frames - reference[:, None]).flatten(0, 1)
        return z_last, pred, self.clm(diff).reshape(frames.shape[0], frames.shape[1])


class _DriftBatchGraph(nn.Module):
    """The drift head on B windows: frames (B, c, 3, H, W), references (B, 3, H, W) -> (B, h)."""

    def __init__(self, head: DriftHead) -> None:
        super().__init__()
        self.head = head

    def forward(self, frames: Tensor, reference: Tensor) -> Tensor:
        return self.head.drift(frames, reference)


def _export(module: nn.Module, args: tuple[Tensor, ...], names: Sequence[str], outputs: Sequence[str],
            path: Path, dynamic_shapes: dict[str, Any] | None = None) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    # The exporter's own progress and INFO chatter would drown a command's output.
    noisy = [logging.getLogger(n) for n in ("torch", "torch.onnx", "onnxscript", "onnx_ir")]
    levels = [lg.level for lg in noisy]
    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")
        for lg in noisy:
            lg.setLevel(logging.ERROR)
        try:
            torch.onnx.export(module.eval(), args, str(tmp), dynamo=True, external_data=False,
                              input_names=list(names), output_names=list(outputs), verbose=False,
                              dynamic_shapes=dynamic_shapes)
        except Exception as exc:
            tmp.unlink(missing_ok=True)
            raise InferenceError(f"ONNX export of {path.name} failed: {exc}") from exc
        finally:
            for lg, level in zip(noisy, levels, strict=True):
                lg.setLevel(level)
    os.replace(tmp, path)


PAD_CHANNELS = 16  # OpenVINO's CPU block size: padded_tfm rounds the second ConvLSTM's state up to it


def padded_size(channels: int) -> int:
    return -(-channels // PAD_CHANNELS) * PAD_CHANNELS


def padded_tfm(tfm: TFM) -> TFM:
    """A copy of ``tfm`` computing the same function with the second ConvLSTM's state padded to
    a multiple of ``PAD_CHANNELS`` channels (140 -> 144), for export.

    OpenVINO's CPU kernels work on blocks of 16 channels; at 140 the four gates of the 560-channel
    convolution split off mid-block. The extra channels have zero weights and bias in every gate,
    so their state stays exactly zero (c = sigmoid(0) * 0 + sigmoid(0) * tanh(0) = 0, h = 0) and the
    decoder gives them zero weights: the outputs are the same (measured about 4 % faster).
    """
    hidden = tfm.lstm2.hidden_dim
    padded = padded_size(hidden)
    if padded == hidden:
        return tfm
    out = copy.deepcopy(tfm)
    old = tfm.lstm2.conv
    n_in = old.in_channels - hidden  # the cell's input channels (h1 and the pose tiles)
    k_lstm, k_dec = tfm.config.lstm_kernel, tfm.config.conv_kernel
    conv = nn.Conv2d(n_in + padded, 4 * padded, k_lstm, padding=k_lstm // 2, bias=True)
    dec = nn.Conv2d(padded, tfm.dec1.out_channels, k_dec, padding=k_dec // 2)
    with torch.no_grad():
        conv.weight.zero_()
        assert conv.bias is not None and old.bias is not None
        assert dec.bias is not None and tfm.dec1.bias is not None
        conv.bias.zero_()
        for g in range(4):  # gate g of the original sits at rows g*hidden.., of the copy at g*padded..
            rows, src = slice(g * padded, g * padded + hidden), slice(g * hidden, (g + 1) * hidden)
            conv.weight[rows, :n_in + hidden] = old.weight[src]
            conv.bias[rows] = old.bias[src]
        dec.weight.zero_()
        dec.weight[:, :hidden] = tfm.dec1.weight
        dec.bias.copy_(tfm.dec1.bias)
    out.lstm2.conv, out.lstm2.hidden_dim, out.dec1 = conv, padded, dec
    return out.eval()


GRAPHS = ("encoder", "rollout", "step", "clm", "drift")
# A fleet's batched graphs (workstation/models/batching.py), exported only when a fleet asks.
BATCH_GRAPHS = ("step_batch", "drift_batch")
MAX_BATCH = 64
# What each graph takes and gives (the ONNX input and output names, in order):
#   encoder: frame (1, 3, H, W)                               -> enc (1, 128, S, S)
#   rollout: enc_old (c-1, 128, S, S), x_last, poses (c+h, 6) [, x_base]  -> z_last, pred (h, 3, H, W)
#            (x_base, the context mean (1, 3, H, W), only for a `denoise` TFM)
#   step:    the same + reference (3, H, W)                   -> z_last, pred, s (1+h,)
#   clm:     frames (N, 3, H, W), reference; N dynamic        -> s (N,)
#   drift:   frames (c, 3, H, W), reference                   -> drift (h,); the drift head's graph
#   step_batch:  enc_old (B, c-1, ...), x_last (B, ...), poses (B, c+h, 6), reference (B, ...)
#                -> z_last (B, ...), pred (B, h, ...), s (B, 1+h); B dynamic
#   drift_batch: frames (B, c, 3, H, W), reference (B, 3, H, W) -> drift (B, h); B dynamic
# (the CLM graph batches as it is: its N is dynamic, and the fleet hands it frame - reference.)


def export_dir(bundle: ModelBundle, cache_dir: Path | None = None) -> Path:
    """Where this bundle's exported graphs live: keyed by the weights and this module's format."""
    if not bundle.digest:
        raise InferenceError("bundle has no digest: load it with load_model_folder or bundle_from_modules")
    key = f"{bundle.digest[:20]}-x{EXPORT_FORMAT}-torch{torch.__version__.split('+')[0]}"
    return (cache_dir or default_cache_dir()) / "onnx" / key


GraphSpec = tuple[nn.Module, tuple[Tensor, ...], list[str], list[str], dict[str, Any] | None]


def takes_base(cfg: TFMConfig) -> bool:
    """Whether the rollout graphs take ``x_base``, the context mean (``denoise`` models)."""
    return cfg.output == "denoise"


def _base(cfg: TFMConfig, frames: F32) -> list[F32]:
    """The rollout graphs' ``x_base`` input for one window of c frames, if they take one."""
    return [frames.mean(axis=0, keepdims=True, dtype=np.float32)] if takes_base(cfg) else []


def _graph_spec(bundle: ModelBundle, name: str) -> GraphSpec:
    """(module, example inputs, input names, output names, dynamic shapes) of graph ``name``."""
    cfg = bundle.tfm_config
    c, h = cfg.context, cfg.horizon
    img = (cfg.image_channels, cfg.image_size, cfg.image_size)
    x_last, ref = torch.rand(1, *img), torch.rand(*img)
    if name == "drift":
        return _DriftGraph(_drift_head(bundle)), (torch.rand(c, *img), ref), ["frames", "reference"], \
            ["drift"], None
    if name in BATCH_GRAPHS:
        return _batch_spec(bundle, name)
    if name == "clm":
        dynamic = {"frames": {0: torch.export.Dim("n", min=1, max=4096)}, "reference": None}
        return _CLMGraph(bundle.clm), (torch.rand(h + 1, *img), ref), ["frames", "reference"], ["s"], dynamic
    tfm = padded_tfm(bundle.tfm)  # the same function, friendlier to the CPU kernels
    if name == "encoder":
        return _EncoderGraph(tfm), (x_last,), ["frame"], ["enc"], None
    enc_old = torch.zeros(c - 1, cfg.enc_channels[1], cfg.latent_size, cfg.latent_size)
    poses = torch.zeros(c + h, cfg.pose_dim)
    base: tuple[Tensor, ...] = (torch.rand(1, *img),) if takes_base(cfg) else ()
    base_name = ["x_base"] if base else []
    if name == "rollout":
        return _RolloutGraph(tfm), (enc_old, x_last, poses, *base), \
            ["enc_old", "x_last", "poses", *base_name], ["z_last", "pred"], None
    return _StepGraph(tfm, bundle.clm), (enc_old, x_last, poses, ref, *base), \
        ["enc_old", "x_last", "poses", "reference", *base_name], ["z_last", "pred", "s"], None


def _batch_spec(bundle: ModelBundle, name: str) -> GraphSpec:
    """The batched graphs, exported with a dynamic batch (example at B = 2, so that no size is
    taken for a constant)."""
    cfg = bundle.tfm_config
    c, h, b = cfg.context, cfg.horizon, 2
    img = (cfg.image_channels, cfg.image_size, cfg.image_size)
    batch = torch.export.Dim("b", min=1, max=MAX_BATCH)
    ref = torch.rand(b, *img)
    if name == "drift_batch":
        return _DriftBatchGraph(_drift_head(bundle)), (torch.rand(b, c, *img), ref), \
            ["frames", "reference"], ["drift"], {"frames": {0: batch}, "reference": {0: batch}}
    enc_old = torch.zeros(b, c - 1, cfg.enc_channels[1], cfg.latent_size, cfg.latent_size)
    args: tuple[Tensor, ...] = (enc_old, torch.rand(b, *img), torch.zeros(b, c + h, cfg.pose_dim), ref)
    names = ["enc_old", "x_last", "poses", "reference"]
    if takes_base(cfg):
        args, names = (*args, torch.rand(b, *img)), [*names, "x_base"]
    return _StepBatchGraph(padded_tfm(bundle.tfm), bundle.clm), args, names, ["z_last", "pred", "s"], \
        {n: {0: batch} for n in names}


def _graph_file(bundle: ModelBundle, name: str) -> str:
    if name == "drift":
        return f"drift-{_drift_key(bundle)}.onnx"
    if name == "drift_batch":
        return f"drift_batch-{_drift_key(bundle)}.onnx"
    return f"{name}.onnx"


def export_graph(bundle: ModelBundle, name: str, cache_dir: Path | None = None) -> Path:
    """Export one graph of this bundle to ONNX, or find it in the cache; returns the file."""
    if name not in GRAPHS + BATCH_GRAPHS:
        raise InferenceError(f"unknown graph {name!r}; one of {GRAPHS + BATCH_GRAPHS}")
    folder = export_dir(bundle, cache_dir)
    path = folder / _graph_file(bundle, name)
    weights = _weights_digest(bundle, name)
    if path.is_file() and _unbound(path, weights) is None:
        return path
    # Two commands started together (two experiment queues, a test beside a demo) share the
    # cache: the second waits for the first's export and then uses it.
    with cache_lock(folder):
        if path.is_file():
            why = _unbound(path, weights)
            if why is None:
                return path
            log.warning("cached graph %s not used: %s; exporting it again from the weights", path, why)
        module, args, ins, outs, dynamic = _graph_spec(bundle, name)
        t0 = time.perf_counter()
        # Said before it starts: the first export of a model folder takes minutes on a 2-core CPU.
        log.info("exporting the %s graph to %s (once per model folder; the TFM's takes 1-4 min on a "
                 "2-core CPU, the others seconds)", name, path)
        _export(module, args, ins, outs, path, dynamic)
        _bind(path, weights)
        log.info("exported %s in %.1f s", path, time.perf_counter() - t0)
    return path


@contextlib.contextmanager
def cache_lock(folder: Path) -> Iterator[None]:
    """Hold an exclusive lock on a cache folder across processes (``flock`` on ``folder/.lock``).

    OpenVINO's compiled-blob cache is not safe to fill from two processes at once: the second
    ``compile_model`` fails with "cannot set permissions" on the first's half-written blob.
    """
    folder.mkdir(parents=True, exist_ok=True)
    with (folder / ".lock").open("a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


# --- the cache entry bound to its weights (issue 16) ---------------------------------------
# The cache key is only a folder name: any file put at the path would be run. Each graph has a
# binding beside it, <graph>.onnx.json: the sha256 of the weights it was exported from, this
# module's export format, and the sha256 of the ONNX file as written. A graph whose binding is
# missing, names other weights, or does not match the file is exported again.

def _weights_digest(bundle: ModelBundle, name: str) -> str:
    """The weights graph ``name`` is a function of: the drift head's for ``drift``, else the
    folder's digest (TFM, CLM and scaler)."""
    if name in ("drift", "drift_batch"):
        return bundle.drift_digest or _drift_key(bundle)
    return bundle.digest


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def binding_path(path: Path) -> Path:
    return path.with_name(path.name + ".json")


def _bind(path: Path, weights: str) -> None:
    record = {"weights_sha256": weights, "export_format": EXPORT_FORMAT, "onnx_sha256": _file_sha256(path)}
    tmp = binding_path(path).with_name(f".{path.name}.json.tmp{os.getpid()}")
    tmp.write_text(json.dumps(record, indent=1) + "\n")
    os.replace(tmp, binding_path(path))


def _unbound(path: Path, weights: str) -> str | None:
    """Why the cached graph at ``path`` may not be run for ``weights``, or None when it may."""
    try:
        record = json.loads(binding_path(path).read_text())
    except FileNotFoundError:
        return "no binding to the weights beside it"
    except (OSError, ValueError) as exc:
        return f"its binding does not read ({exc})"
    if not isinstance(record, dict):
        return "its binding is not a JSON object"
    if record.get("weights_sha256") != weights:
        return f"it was exported from other weights ({str(record.get('weights_sha256'))[:16]}...)"
    if record.get("export_format") != EXPORT_FORMAT:
        return f"it has export format {record.get('export_format')}, not {EXPORT_FORMAT}"
    if record.get("onnx_sha256") != _file_sha256(path):
        return "the file changed since it was exported (sha256 differs)"
    return None


def bundle_graphs(bundle: ModelBundle) -> tuple[str, ...]:
    """The graphs this bundle has: every one, less the drift head's when it has none."""
    return GRAPHS if bundle.drift is not None else tuple(g for g in GRAPHS if g != "drift")


def export_onnx(bundle: ModelBundle, cache_dir: Path | None = None,
                graphs: Sequence[str] | None = None) -> dict[str, Path]:
    """Export (or find in the cache) the named graphs; a predictor does this lazily, on first use."""
    return {name: export_graph(bundle, name, cache_dir) for name in graphs or bundle_graphs(bundle)}


# --- exported fast path -------------------------------------------------------------------


class _Engine(Protocol):
    precision: str

    def run(self, inputs: Sequence[F32]) -> list[F32]: ...


class _OpenVINOEngine:
    def __init__(self, path: Path, threads: int, precision: str, cache_dir: Path) -> None:
        import openvino as ov

        core = ov.Core()
        core.set_property({"CACHE_DIR": str(cache_dir / "openvino")})
        config: dict[str, Any] = {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_NUM_THREADS": threads}
        if precision != "default":
            config["INFERENCE_PRECISION_HINT"] = precision
        with cache_lock(cache_dir / "openvino"):
            self._compiled = core.compile_model(str(path), "CPU", config)
        self._request = self._compiled.create_infer_request()
        got = str(self._compiled.get_property("INFERENCE_PRECISION_HINT")).lower()
        self.precision = "bf16" if "bf16" in got or "bfloat16" in got else (
            "f16" if "f16" in got or "float16" in got else "f32")

    def run(self, inputs: Sequence[F32]) -> list[F32]:
        result = self._request.infer(list(inputs))
        return [np.asarray(result[out]) for out in self._compiled.outputs]


def _openvino_precision(requested: str) -> str:
    """What OpenVINO's CPU plugin will compute in: the request, or its own default for this CPU."""
    if requested != "default":
        return requested
    import openvino as ov

    got = str(ov.Core().get_property("CPU", "INFERENCE_PRECISION_HINT")).lower()
    return "bf16" if "bf16" in got or "bfloat16" in got else ("f16" if "f16" in got else "f32")


class _ORTEngine:
    precision = "f32"

    def __init__(self, path: Path, threads: int) -> None:
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self._session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        self._names = [i.name for i in self._session.get_inputs()]

    def run(self, inputs: Sequence[F32]) -> list[F32]:
        return [np.asarray(o) for o in self._session.run(None, dict(zip(self._names, inputs, strict=True)))]


class _EncodingCache:
    """Encodings of recently seen frames, found by comparing contents (frames arrive as new arrays)."""

    def __init__(self, size: int) -> None:
        self._items: deque[tuple[F32, F32]] = deque(maxlen=size)
        self.hits = 0
        self.misses = 0

    def get(self, frame: F32) -> F32 | None:
        probe = frame[:, ::8, ::8]  # a 1/64 sample rejects most non-matching entries cheaply
        for stored, enc in reversed(self._items):
            if np.array_equal(stored[:, ::8, ::8], probe) and np.array_equal(stored, frame):
                self.hits += 1
                return enc
        self.misses += 1
        return None

    def put(self, frame: F32, enc: F32) -> None:
        if self._items and np.array_equal(self._items[-1][0], frame):
            return  # predict() and step() on the same window: keep one entry
        self._items.append((frame.copy(), enc))


class ExportedPredictor:
    """ONNX graphs on OpenVINO or onnxruntime; same results as :class:`EagerPredictor` within tolerance.

    Not for concurrent calls: the controller runs it on one inference thread.
    """

    def __init__(self, bundle: ModelBundle, backend: str = "openvino", precision: str = "default",
                 threads: int | None = None, cache_dir: Path | None = None) -> None:
        if backend not in ("openvino", "onnxruntime"):
            raise InferenceError(f"exported backend must be openvino or onnxruntime, got {backend!r}")
        if precision not in PRECISIONS:
            raise InferenceError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        if backend == "onnxruntime" and precision == "bf16":
            raise InferenceError("onnxruntime's CPU provider runs these graphs in f32 only")
        self.bundle = bundle
        self.backend = backend
        self.threads = threads or default_threads()
        self.cache_dir = cache_dir or default_cache_dir()
        self._precision_request = precision
        module = "openvino" if backend == "openvino" else "onnxruntime"
        try:
            __import__(module)
        except ImportError as exc:
            raise InferenceError(f"backend {backend}: the {module} package is not installed") from exc
        self.precision = _openvino_precision(precision) if backend == "openvino" else "f32"
        self._engines: dict[str, _Engine] = {}
        cfg = bundle.tfm_config
        self._c, self._h = cfg.context, cfg.horizon
        self.cache = _EncodingCache(size=2 * cfg.context)

    def sibling(self) -> ExportedPredictor:
        """Another predictor on the *same* compiled graphs, with its own context cache: for a
        second frame stream in one process (``bench``'s frame-to-command path) without a second
        compiled copy of the weights. Calls must still not overlap."""
        twin = copy.copy(self)  # shares self._engines: graphs compiled by either serve both
        twin.cache = _EncodingCache(size=2 * self._c)
        return twin

    def _engine(self, name: str) -> _Engine:
        """The compiled graph ``name``, exported and compiled on first use (seconds, then cached)."""
        engine = self._engines.get(name)
        if engine is None:
            path = export_graph(self.bundle, name, self.cache_dir)
            if self.backend == "openvino":
                engine = _OpenVINOEngine(path, self.threads, self._precision_request, path.parent)
            else:
                engine = _ORTEngine(path, self.threads)
            self._engines[name] = engine
        return engine

    def warm_up(self, graphs: Sequence[str] | None = None) -> None:
        """Export and compile now rather than in the first control step."""
        for name in graphs or bundle_graphs(self.bundle):
            self._engine(name)

    def _encodings(self, frames: F32) -> F32:
        encs = []
        for frame in frames[:-1]:
            enc = self.cache.get(frame)
            if enc is None:
                enc = self._engine("encoder").run([frame[None]])[0]
                self.cache.put(frame, enc)
            encs.append(enc)
        return np.concatenate(encs, axis=0)  # (c-1, 128, S, S)

    def predict(self, frames: F32, poses: F32) -> F32:
        f, p = _check_inputs(self.bundle, frames, poses)
        assert p is not None
        z_last, pred = self._engine("rollout").run([self._encodings(f), f[-1:], p,
                                                    *_base(self.bundle.tfm_config, f)])
        self.cache.put(f[-1], z_last)
        return pred

    def locate(self, frames: F32, reference: F32) -> F32:
        fr = _check_images(self.bundle, frames, "frames", batched=True)
        ref = _check_images(self.bundle, reference, "reference", batched=False)
        clm = self._engine("clm")
        chunks = [clm.run([fr[i:i + 1024], ref])[0] for i in range(0, fr.shape[0], 1024)]
        return np.concatenate(chunks) if chunks else np.empty(0, np.float32)

    def step(self, frames: F32, poses: F32, reference: F32) -> StepResult:
        f, p = _check_inputs(self.bundle, frames, poses)
        assert p is not None
        ref = _check_images(self.bundle, reference, "reference", batched=False)
        z_last, pred, s = self._engine("step").run([self._encodings(f), f[-1:], p, ref,
                                                     *_base(self.bundle.tfm_config, f)])
        self.cache.put(f[-1], z_last)
        return StepResult(pred=pred, s_pred=s[1:], s_now=float(s[0]))

    def drift(self, frames: F32, reference: F32) -> F32:
        f, _ = _check_inputs(self.bundle, frames, None)
        ref = _check_images(self.bundle, reference, "reference", batched=False)
        return self._engine("drift").run([f, ref])[0]

    # -- a fleet's batched calls (workstation/models/batching.py) ---------------------------
    def warm_up_batched(self, graphs: Sequence[str] | None = None) -> None:
        """The batched twins of ``graphs`` (the CLM batches as it is)."""
        for name in graphs or bundle_graphs(self.bundle):
            if f"{name}_batch" in BATCH_GRAPHS:
                self._engine(f"{name}_batch")

    def locate_batch(self, requests: Sequence[tuple[F32, F32]]) -> list[F32]:
        """``locate`` for several (frames, reference) pairs in one CLM call: the graph takes
        frame - reference, so the differences go in with a zero reference (the same values)."""
        diffs = []
        for frames, reference in requests:
            fr = _check_images(self.bundle, frames, "frames", batched=True)
            diffs.append(fr - _check_images(self.bundle, reference, "reference", batched=False)[None])
        zero = np.zeros(diffs[0].shape[1:], np.float32)
        s = self.locate(np.concatenate(diffs), zero)
        bounds = np.cumsum([0] + [d.shape[0] for d in diffs])
        return [s[a:b] for a, b in itertools.pairwise(bounds)]

    def drift_batch(self, requests: Sequence[tuple[F32, F32]]) -> list[F32]:
        frames = np.stack([_check_inputs(self.bundle, f, None)[0] for f, _ in requests])
        refs = np.stack([_check_images(self.bundle, r, "reference", batched=False) for _, r in requests])
        out = self._engine("drift_batch").run([frames, refs])[0]
        return [out[i] for i in range(len(requests))]

    def step_batch(self, requests: Sequence[tuple[F32, F32, F32]],
                   owners: Sequence[ExportedPredictor]) -> list[StepResult]:
        """``step`` for several windows, each with the context cache of the predictor (a
        :meth:`sibling`) that owns its finger's stream."""
        fs, ps, refs, encs = [], [], [], []
        for (frames, poses, reference), owner in zip(requests, owners, strict=True):
            f, p = _check_inputs(self.bundle, frames, poses)
            assert p is not None
            fs.append(f)
            ps.append(p)
            refs.append(_check_images(self.bundle, reference, "reference", batched=False))
            encs.append(owner._encodings(f))
        bases = [b for f in fs for b in _base(self.bundle.tfm_config, f)]  # each (1, 3, H, W)
        z_last, pred, s = self._engine("step_batch").run(
            [np.stack(encs), np.stack([f[-1] for f in fs]), np.stack(ps), np.stack(refs),
             *([np.concatenate(bases)] if bases else [])])
        out = []
        for i, owner in enumerate(owners):
            owner.cache.put(fs[i][-1], z_last[i:i + 1])
            out.append(StepResult(pred=pred[i], s_pred=s[i, 1:], s_now=float(s[i, 0])))
        return out


def make_predictor(bundle: ModelBundle, backend: str = "auto", *, precision: str = "default",
                   threads: int | None = None, cache_dir: Path | None = None) -> Predictor:
    """The predictor for ``backend``; ``auto`` takes the fastest one that is installed."""
    if backend not in BACKENDS:
        raise InferenceError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if precision not in PRECISIONS:
        raise InferenceError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if backend == "eager":
        if precision == "bf16":
            raise InferenceError("the eager reference runs in f32 only")
        return EagerPredictor(bundle, threads)
    if backend != "auto":
        return ExportedPredictor(bundle, backend, precision, threads, cache_dir)
    if torch.cuda.is_available():  # a GPU machine: the fast path is the GPU (not measured here)
        from workstation.models.device import DevicePredictor

        gpu = DevicePredictor(bundle, "cuda", precision, threads)
        log.info("backend auto: CUDA device %s, %s", torch.cuda.get_device_name(0), gpu.precision)
        return gpu
    for candidate in ("openvino", "onnxruntime"):
        try:
            return ExportedPredictor(bundle, candidate, precision, threads, cache_dir)
        except InferenceError as exc:
            log.warning("backend %s unavailable (%s), trying the next", candidate, exc)
    return EagerPredictor(bundle, threads)
