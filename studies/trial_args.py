"""(shared) The command-line checks every closed-loop study makes before any work: the zones, the
scenes a zone, and that the seed is not a registered evaluation seed (a design diagnostic spends
an evaluation seed as tuning does: workstation/experiment/seeds.toml)."""

from __future__ import annotations

import argparse

from protocol.settings import ConfigError


def parse_zones(p: argparse.ArgumentParser, text: str) -> list[int]:
    """``--zones`` as a list of thesis zones (1, 2, 3), or a one-line error."""
    try:
        zones = [int(z) for z in text.split(",")]
    except ValueError:
        p.error(f"--zones: expected comma-separated zones, got {text!r}")
    if not zones or not set(zones) <= {1, 2, 3}:
        p.error(f"--zones: zones are 1, 2, 3, got {text!r}")
    return zones


def check_repeats(p: argparse.ArgumentParser, repeats: int) -> None:
    if not 1 <= repeats <= 50:
        p.error("--repeats must be 1..50")


def refuse_evaluation_seed(p: argparse.ArgumentParser, seed: int) -> None:
    """Tune and diagnose on a tuning seed only: a registered evaluation seed is refused."""
    from workstation.experiment.seeds import refuse_tuning

    try:
        refuse_tuning(seed)
    except ConfigError as exc:
        p.error(str(exc))
