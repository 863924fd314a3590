"""The controller gains every experiment and the demo use unless told otherwise.

They live in ``tuned.toml`` beside this file (``[controller]`` and ``[contact]``
tables, the same ones ``tfm-workstation run --config`` reads), chosen on tuning
seeds that the reported tables never use; docs/experiments.md says how.
"""

from __future__ import annotations

from pathlib import Path

TUNED_CONFIG = Path(__file__).resolve().with_name("tuned.toml")


def tuned_config_path() -> Path:
    return TUNED_CONFIG
