"""A model folder: everything needed to run the models, loadable on its own.

    DIR/
      model.json    manifest: format, sha256 of each file below, free-form "meta" (training info)
      tfm.pt        {"kind": "tfm", "format", "config": TFMConfig dict, "dtype", "state_dict"}
      clm.pt        {"kind": "clm", "format", "config": CLMConfig dict, "dtype", "state_dict"}
      scalers.json  the PoseScaler the TFM was trained with
      drift.pt      optional: {"kind": "drift", ...} the drift head d-FPC reads its predicted
                    stem motion from (workstation/models/drift.py)
      controller.toml  optional: the [controller] and [contact] tables the models were tuned
                    with; every command's default gains (workstation/control/stack.py)

Weights load with ``torch.load(..., weights_only=True)`` (tensors and plain containers
only, never pickle'd code). The manifest's hashes catch a folder that mixes files of
different saves (a TFM retrained without its scaler, a file copied in by hand): such a
folder is refused with an error that names the file, rather than run with the wrong
scaling. ``half=True`` stores the float weights as fp16 (half the size, for the shipped
default); they are loaded back as fp32.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from workstation.models import DEFAULT_MODEL_DIR, MANIFEST
from workstation.models.clm import CLM, CLMConfig
from workstation.models.drift import DriftConfig, DriftHead
from workstation.models.scaling import PoseScaler, ScalerError
from workstation.models.tfm import TFM, TFMConfig

FOLDER_FORMAT = 1  # bump when the layout or the .pt contents change
TFM_FILE = "tfm.pt"
CLM_FILE = "clm.pt"
SCALER_FILE = "scalers.json"
DRIFT_FILE = "drift.pt"
CONTROLLER_FILE = "controller.toml"
TURN_FILE = "turn.json"  # the PFC's turn model (workstation/control/pfc.py), optional
SIGNED_FILES = (TFM_FILE, CLM_FILE, SCALER_FILE, DRIFT_FILE, CONTROLLER_FILE, TURN_FILE)


__all__ = ["DEFAULT_MODEL_DIR", "ModelBundle", "ModelFolderError", "load_model_folder", "save_model_folder"]


class ModelFolderError(ValueError):
    """A model folder is missing, incomplete, inconsistent or corrupt; the message says which file and why."""


@dataclass(frozen=True)
class ModelBundle:
    tfm: TFM  # eval mode, fp32
    clm: CLM  # eval mode, fp32
    scaler: PoseScaler  # poses -> TFM input scale
    tfm_config: TFMConfig
    clm_config: CLMConfig
    path: Path | None = None  # the folder it came from; None when built in memory
    digest: str = ""  # sha256 over the folder's files (cache key for exported models); "" in memory
    meta: Mapping[str, Any] | None = None  # the manifest's free-form "meta" (how it was trained)
    drift: DriftHead | None = None  # the drift head, when the folder has one (eval mode, fp32)
    drift_digest: str = ""  # sha256 of drift.pt (the drift graph's cache key); "" without one


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _model_payload(kind: str, model: TFM | CLM | DriftHead, half: bool) -> dict[str, Any]:
    state: dict[str, torch.Tensor] = {}
    for key, tensor in model.state_dict().items():
        t = tensor.detach().to("cpu")
        if half and t.is_floating_point():
            if torch.any(t.abs() > torch.finfo(torch.float16).max):
                raise ModelFolderError(f"{kind} weight {key} exceeds the fp16 range: save with half=False")
            t = t.to(torch.float16)
        state[key] = t.clone().contiguous()
    return {"kind": kind, "format": FOLDER_FORMAT, "config": model.config.to_dict(),
            "dtype": "float16" if half else "float32", "state_dict": state}


def _save_pt(path: Path, payload: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def save_model_folder(directory: str | Path, tfm: TFM | None = None, clm: CLM | None = None,
                      scaler: PoseScaler | None = None, *, half: bool = False,
                      meta: Mapping[str, Any] | None = None, drift: DriftHead | None = None,
                      controller_toml: str | None = None, turn_json: str | None = None) -> Path:
    """Write the given parts into ``directory`` (created if needed) and re-sign the manifest.

    Parts not given are kept if the folder has them, so the TFM and the CLM can be
    trained separately into the same folder. A TFM needs its scaler: pass it, or have
    one in the folder already. ``meta`` (JSON-serialisable) replaces the manifest's.
    ``controller_toml`` is the text of the gains the models were tuned with (controller.toml),
    ``turn_json`` that of the PFC's turn model (turn.json).
    """
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    if tfm is not None and scaler is None and not (d / SCALER_FILE).is_file():
        raise ModelFolderError(f"{d}: a TFM needs its PoseScaler (pass scaler=)")
    if tfm is not None and scaler is not None and scaler.dim != tfm.config.pose_dim:
        raise ModelFolderError(f"scaler has {scaler.dim} components, the TFM expects {tfm.config.pose_dim}")
    if tfm is not None:
        _save_pt(d / TFM_FILE, _model_payload("tfm", tfm, half))
    if clm is not None:
        _save_pt(d / CLM_FILE, _model_payload("clm", clm, half))
    if drift is not None:
        _save_pt(d / DRIFT_FILE, _model_payload("drift", drift, half))
    if scaler is not None:
        _atomic_write(d / SCALER_FILE, scaler.to_json().encode())
    if controller_toml is not None:
        _atomic_write(d / CONTROLLER_FILE, controller_toml.encode())
    if turn_json is not None:
        _atomic_write(d / TURN_FILE, turn_json.encode())
    old_meta: Any = None
    if (d / MANIFEST).is_file():
        try:
            old_meta = json.loads((d / MANIFEST).read_text()).get("meta")
        except (json.JSONDecodeError, AttributeError):
            old_meta = None
    files = {name: {"sha256": _sha256(d / name)} for name in SIGNED_FILES if (d / name).is_file()}
    manifest = {"format": FOLDER_FORMAT, "files": files,
                "meta": dict(meta) if meta is not None else old_meta}
    try:
        text = json.dumps(manifest, indent=2, sort_keys=True)
    except TypeError as exc:
        raise ModelFolderError(f"meta is not JSON-serialisable: {exc}") from None
    _atomic_write(d / MANIFEST, text.encode())
    return d


def _read_manifest(d: Path) -> dict[str, Any]:
    if not d.is_dir():
        raise ModelFolderError(f"{d}: model folder not found")
    path = d / MANIFEST
    if not path.is_file():
        raise ModelFolderError(f"{d}: not a model folder (no {MANIFEST}); save one with save_model_folder")
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelFolderError(f"{path}: not valid JSON: {exc}") from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("files"), dict):
        raise ModelFolderError(f"{path}: expected an object with a 'files' table")
    if manifest.get("format") != FOLDER_FORMAT:
        raise ModelFolderError(f"{path}: folder format {manifest.get('format')!r}, this code reads "
                               f"{FOLDER_FORMAT}")
    return manifest


def _check_file(d: Path, manifest: dict[str, Any], name: str, what: str) -> Path:
    path = d / name
    entry = manifest["files"].get(name)
    if not path.is_file():
        raise ModelFolderError(f"{d}: missing {name} ({what})")
    if not isinstance(entry, dict) or not isinstance(entry.get("sha256"), str):
        raise ModelFolderError(f"{d}: {name} is not listed in {MANIFEST}: it was not saved with this folder")
    actual = _sha256(path)
    if actual != entry["sha256"]:
        raise ModelFolderError(f"{path}: does not match {MANIFEST} (sha256 {actual[:12]}..., manifest "
                               f"{entry['sha256'][:12]}...): the folder mixes files from different saves")
    return path


def _load_module(path: Path, kind: str) -> TFM | CLM | DriftHead:
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt / unsafe files
        raise ModelFolderError(f"{path}: cannot load weights: {exc}") from None
    if not isinstance(payload, dict) or payload.get("kind") != kind:
        got = payload.get("kind") if isinstance(payload, dict) else type(payload).__name__
        raise ModelFolderError(f"{path}: expected {kind} weights, found {got!r}")
    if payload.get("format") != FOLDER_FORMAT:
        raise ModelFolderError(f"{path}: format {payload.get('format')!r}, this code reads {FOLDER_FORMAT}")
    config_d, state = payload.get("config"), payload.get("state_dict")
    if not isinstance(config_d, dict) or not isinstance(state, dict):
        raise ModelFolderError(f"{path}: needs a 'config' dict and a 'state_dict'")
    model: nn.Module
    try:
        if kind == "tfm":
            model = TFM(TFMConfig.from_dict(config_d))
        elif kind == "clm":
            model = CLM(CLMConfig.from_dict(config_d))
        else:
            model = DriftHead(DriftConfig.from_dict(config_d))
    except (TypeError, ValueError) as exc:
        raise ModelFolderError(f"{path}: bad {kind} config: {exc}") from None
    state32 = {k: (v.float() if isinstance(v, torch.Tensor) and v.is_floating_point() else v)
               for k, v in state.items()}
    try:
        model.load_state_dict(state32, strict=True)
    except RuntimeError as exc:
        raise ModelFolderError(f"{path}: weights do not fit the saved config: {exc}") from None
    for key, tensor in model.state_dict().items():
        if tensor.is_floating_point() and not torch.isfinite(tensor).all():
            raise ModelFolderError(f"{path}: weight {key} has NaN or infinite values")
    model.eval()
    assert isinstance(model, TFM | CLM | DriftHead)
    return model


def load_tfm(directory: str | Path) -> tuple[TFM, PoseScaler]:
    """Just the TFM and its scaler (e.g. to evaluate it before a CLM exists)."""
    d = Path(directory)
    manifest = _read_manifest(d)
    tfm = _load_module(_check_file(d, manifest, TFM_FILE, "the TFM weights"), "tfm")
    scaler_path = _check_file(d, manifest, SCALER_FILE, "the TFM's pose scaler")
    try:
        scaler = PoseScaler.from_json(scaler_path.read_text())
    except (ScalerError, UnicodeDecodeError) as exc:
        raise ModelFolderError(f"{scaler_path}: {exc}") from None
    assert isinstance(tfm, TFM)
    if scaler.dim != tfm.config.pose_dim:
        raise ModelFolderError(f"{scaler_path}: {scaler.dim} components, {TFM_FILE} expects "
                               f"{tfm.config.pose_dim}")
    return tfm, scaler


def load_clm(directory: str | Path) -> CLM:
    d = Path(directory)
    manifest = _read_manifest(d)
    clm = _load_module(_check_file(d, manifest, CLM_FILE, "the CLM weights"), "clm")
    assert isinstance(clm, CLM)
    return clm


def load_drift(directory: str | Path) -> DriftHead | None:
    """The folder's drift head, or None when it has none (it is optional)."""
    path = _optional_file(directory, DRIFT_FILE, "the drift head")
    if path is None:
        return None
    head = _load_module(path, "drift")
    assert isinstance(head, DriftHead)
    return head


def load_model_folder(directory: str | Path) -> ModelBundle:
    """TFM + CLM + scaler from a folder written by :func:`save_model_folder`; raises ModelFolderError."""
    d = Path(directory)
    manifest = _read_manifest(d)
    tfm, scaler = load_tfm(d)
    clm = load_clm(d)
    if clm.config.image_size != tfm.config.image_size:
        raise ModelFolderError(f"{d}: CLM takes {clm.config.image_size}px images, TFM makes "
                               f"{tfm.config.image_size}px")
    # The exported-graph cache key: TFM, CLM and scaler only, so that retraining the drift head
    # (its graph is keyed by drift_digest) or retuning controller.toml re-exports nothing.
    digest = hashlib.sha256("".join(manifest["files"][n]["sha256"]
                                    for n in (TFM_FILE, CLM_FILE, SCALER_FILE)).encode()).hexdigest()
    meta = manifest.get("meta")
    drift = load_drift(d)
    if drift is not None and (drift.config.context, drift.config.horizon) != (
            tfm.config.context, tfm.config.horizon):
        raise ModelFolderError(f"{d}: the drift head is for context {drift.config.context}, horizon "
                               f"{drift.config.horizon}; the TFM has {tfm.config.context}, "
                               f"{tfm.config.horizon}")
    drift_digest = str(manifest["files"][DRIFT_FILE]["sha256"]) if drift is not None else ""
    return ModelBundle(tfm=tfm, clm=clm, scaler=scaler, tfm_config=tfm.config, clm_config=clm.config,
                       path=d, digest=digest, meta=meta if isinstance(meta, dict) else None, drift=drift,
                       drift_digest=drift_digest)


def _optional_file(directory: str | Path, name: str, what: str) -> Path | None:
    """An optional file of the folder, checked against the manifest; None when it has none
    (neither listed nor present)."""
    d = Path(directory)
    manifest = _read_manifest(d)
    if name not in manifest["files"] and not (d / name).is_file():
        return None
    return _check_file(d, manifest, name, what)


def controller_tables_path(directory: str | Path) -> Path | None:
    """The folder's controller.toml, checked against the manifest; None when it has none."""
    return _optional_file(directory, CONTROLLER_FILE, "the gains the models were tuned with")


def turn_model_path(directory: str | Path) -> Path | None:
    """The folder's turn model (turn.json), checked against the manifest; None when it has none."""
    return _optional_file(directory, TURN_FILE, "the PFC's turn model")


def bundle_from_modules(tfm: TFM, clm: CLM, scaler: PoseScaler) -> ModelBundle:
    """A bundle of in-memory models (tests, freshly trained weights); ``digest`` from the weights."""
    h = hashlib.sha256()
    for prefix, model in (("tfm", tfm), ("clm", clm)):
        h.update(json.dumps(model.config.to_dict(), sort_keys=True).encode())
        for key, tensor in sorted(model.state_dict().items()):
            h.update(f"{prefix}.{key}".encode())
            h.update(tensor.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
    h.update(scaler.to_json().encode())
    return ModelBundle(tfm=tfm.eval(), clm=clm.eval(), scaler=scaler, tfm_config=tfm.config,
                       clm_config=clm.config, path=None, digest=h.hexdigest())


def random_bundle(seed: int = 0, tfm_config: TFMConfig | None = None,
                  clm_config: CLMConfig | None = None) -> ModelBundle:
    """Untrained models with seeded weights: for benchmarks and tests, never for control."""
    gen_state = torch.random.get_rng_state()
    try:
        torch.manual_seed(seed)
        tfm, clm = TFM(tfm_config), CLM(clm_config)
    finally:
        torch.random.set_rng_state(gen_state)
    dim = tfm.config.pose_dim
    scaler = PoseScaler(tuple([-1.0] * dim), tuple([1.0] * dim))
    return bundle_from_modules(tfm, clm, scaler)
