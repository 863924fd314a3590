"""Loading the models for the live loop through the inference fast path."""

from __future__ import annotations

from pathlib import Path
from typing import Any

DEFAULT_MODEL_DIR = Path(__file__).resolve().parent.parent / "models" / "default"


class ModelMissing(RuntimeError):
    """The controller needs a model folder that is not there; the message says what to do."""


def load_models(model_dir: Path, backend: str = "auto", threads: int | None = None) -> tuple[Any, Any]:
    """(bundle, predictor) for a model folder; ModelMissing when the folder is absent."""
    if not (model_dir / "model.json").exists():
        raise ModelMissing(f"no model folder at {model_dir}")
    from workstation.inference import make_predictor
    from workstation.models.folder import load_model_folder

    bundle = load_model_folder(model_dir)
    return bundle, make_predictor(bundle, backend=backend, threads=threads)
