"""The controller gains every experiment and the demo use unless told otherwise.

They live in ``tuned.toml`` beside this file (``[controller]`` and ``[contact]``
tables, the same ones ``tfm-workstation run --config`` reads), chosen on tuning
seeds that the reported tables never use; docs/experiments.md says how. A user's
``--config FILE`` is laid over them key by key.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from protocol.settings import ConfigError, from_table, load_toml, section
from workstation.control.config import ContactConfig, ControllerConfig

TUNED_CONFIG = Path(__file__).resolve().with_name("tuned.toml")


def tuned_config_path() -> Path:
    return TUNED_CONFIG


def layered_tables(user: Path | None, name: str) -> dict[str, Any]:
    """Table ``[name]`` of tuned.toml with the user's file's ``[name]`` laid over it."""
    table = dict(section(load_toml(TUNED_CONFIG), name, str(TUNED_CONFIG)))
    if user is not None:
        table.update(section(load_toml(user), name, str(user)))
    return table


def control_configs(user: Path | None) -> tuple[ControllerConfig, ContactConfig]:
    where = f"{user or TUNED_CONFIG}"
    try:
        return (from_table(ControllerConfig, layered_tables(user, "controller"), f"{where} [controller]"),
                from_table(ContactConfig, layered_tables(user, "contact"), f"{where} [contact]"))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
