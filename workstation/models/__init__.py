"""Learned models: the Tactile Forward Model, the Contact Localisation Model, their inputs and folders.

Heavy imports (torch) live in ``tfm``, ``clm`` and ``folder``; ``preprocess`` and
``scaling`` need only numpy and OpenCV so a dataset tool can use them on their own.
"""

from pathlib import Path

#: The shipped model folder (TFM, CLM, scalers, drift head and the gains they were tuned with).
DEFAULT_MODEL_DIR = Path(__file__).resolve().parent / "default"
#: The smaller TFM with the default's CLM and gains and no drift head: d-FPC runs the thesis's
#: chain at frame rate on a CPU-only PC (docs/fleet.md). The controller falls back to it.
SMALL_TFM_DIR = Path(__file__).resolve().parent / "small-tfm"
#: The folders shipped with the project, by the name every ``--model`` flag also takes.
SHIPPED_MODELS = {"default": DEFAULT_MODEL_DIR, "small-tfm": SMALL_TFM_DIR}
#: Every model folder's manifest: its files' hashes and ``meta`` (docs/models.md).
MANIFEST = "model.json"


def model_folder(value: str) -> Path:
    """A ``--model`` value: a shipped folder's name (``default``, ``small-tfm``) or a path.

    A path wins over a name when both exist (a folder called ``default`` in the working
    directory is that folder)."""
    path = Path(value)
    if value in SHIPPED_MODELS and not path.exists():
        return SHIPPED_MODELS[value]
    return path
