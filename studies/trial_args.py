"""(shared) The trial selection every closed-loop study takes on its command line (--seed,
--repeats, --zones) and the checks it makes of it before any work: the zones, the scenes a zone,
and that the seed is not a registered evaluation seed (a design diagnostic spends an evaluation
seed as tuning does: workstation/experiment/seeds.toml)."""

from __future__ import annotations

import argparse

from protocol.settings import ConfigError


def add_selection(p: argparse.ArgumentParser, repeats: int, seed: int | None = 101) -> None:
    """--seed (``seed`` by default; None: required), --repeats (scenes a zone) and --zones."""
    if seed is None:
        p.add_argument("--seed", type=int, required=True)
    else:
        p.add_argument("--seed", type=int, default=seed)
    p.add_argument("--repeats", type=int, default=repeats, help=f"scenes a zone (default {repeats})")
    p.add_argument("--zones", default="1,2,3")


def checked_selection(p: argparse.ArgumentParser, args: argparse.Namespace) -> list[int]:
    """The zones of ``add_selection``'s arguments, once the repeats and the seed are checked."""
    zones = parse_zones(p, args.zones)
    check_repeats(p, args.repeats)
    refuse_evaluation_seed(p, args.seed)
    return zones


def check_rate(p: argparse.ArgumentParser, rate: float) -> None:
    """--rate, a held residual yaw rate: within the bridge's residual limit."""
    if not 0.0 < rate <= 1.0:
        p.error("--rate must be in (0, 1] rad/s (the bridge's residual yaw limit is 1)")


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
