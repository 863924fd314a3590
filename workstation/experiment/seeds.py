"""The pre-registered seeds (``seeds.toml`` beside this module): which seed is for what.

``experiment`` marks every table with its seed's standing (:func:`seed_status`), and tuning
scripts call :func:`refuse_tuning` before any work, so that gains are never chosen on a seed
whose tables are reported.
"""

from __future__ import annotations

import datetime
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocol.settings import ConfigError, load_toml

SEEDS_FILE = Path(__file__).with_name("seeds.toml")
STATUSES = ("evaluation", "tuning", "retired", "unregistered")


@dataclass(frozen=True)
class SeedEntry:
    seed: int
    status: str  # evaluation | tuning | retired
    purpose: str  # evaluation: closed-loop | robustness | episodes; else ""
    note: str  # what it is used for, or why it was retired
    written: datetime.date | None = None  # the entry's own date (None: the file's ``written``)


@dataclass(frozen=True)
class SeedRegistry:
    written: datetime.date
    entries: tuple[SeedEntry, ...]

    def entry(self, seed: int) -> SeedEntry | None:
        return next((e for e in self.entries if e.seed == seed), None)

    def status(self, seed: int) -> str:
        e = self.entry(seed)
        return e.status if e is not None else "unregistered"

    def seeds(self, status: str, purpose: str | None = None) -> tuple[int, ...]:
        return tuple(e.seed for e in self.entries
                     if e.status == status and (purpose is None or e.purpose == purpose))


def _entries(data: dict[str, Any], status: str, where: str) -> list[SeedEntry]:
    items = data.get(status, [])
    if not isinstance(items, list):
        raise ConfigError(f"{where}: [[{status}]] must be an array of tables")
    out = []
    for item in items:
        seed = item.get("seed") if isinstance(item, dict) else None
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ConfigError(f"{where}: every [[{status}]] needs seed = a non-negative integer, "
                              f"got {item!r}")
        purpose = str(item.get("purpose", "")) if status == "evaluation" else ""
        if status == "evaluation" and not purpose:
            raise ConfigError(f"{where}: evaluation seed {seed} has no purpose")
        note = str(item.get("use", item.get("why", "")))
        written = _date(item["written"], where, f"seed {seed}'s written") if "written" in item else None
        out.append(SeedEntry(seed, status, purpose, note, written))
    return out


def _date(value: Any, where: str, name: str) -> datetime.date:
    try:
        return value if isinstance(value, datetime.date) else datetime.date.fromisoformat(str(value))
    except ValueError:
        raise ConfigError(f"{where}: {name} must be the date the seeds were written, "
                          f"got {value!r}") from None


def load_registry(path: Path | None = None) -> SeedRegistry:
    """The registry; a ConfigError naming the file on anything malformed (a seed listed twice,
    a missing date)."""
    where = str(path or SEEDS_FILE)
    data = load_toml(path or SEEDS_FILE)
    date = _date(data.get("written"), where, "written")
    entries = [e for status in ("evaluation", "tuning", "retired") for e in _entries(data, status, where)]
    seen: set[int] = set()
    for e in entries:
        if e.seed in seen:
            raise ConfigError(f"{where}: seed {e.seed} is listed twice")
        seen.add(e.seed)
    return SeedRegistry(date, tuple(entries))


def seed_status(seed: int, registry: SeedRegistry | None = None) -> str:
    return (registry or load_registry()).status(seed)


def status_note(seed: int, registry: SeedRegistry | None = None) -> str:
    """One line for a table: what the seed's results may be used for."""
    reg = registry or load_registry()
    e = reg.entry(seed)
    if e is None:
        return (f"Seed {seed} is NOT a registered evaluation seed (workstation/experiment/seeds.toml): "
                "exploratory numbers, not results.")
    if e.status == "evaluation":
        written = (e.written or reg.written).isoformat()
        return f"Seed {seed}: registered evaluation seed ({e.purpose}, written {written})."
    if e.status == "tuning":
        return f"Seed {seed} is the TUNING seed: gains were chosen on it; not results."
    return f"Seed {seed} is RETIRED from evaluation ({e.note}): not results."


def refuse_tuning(seed: int, registry: SeedRegistry | None = None) -> None:
    """Raise ConfigError when ``seed`` is an evaluation seed (tuning there would spend it)."""
    reg = registry or load_registry()
    e = reg.entry(seed)
    if e is not None and e.status == "evaluation":
        tuning = ", ".join(map(str, reg.seeds("tuning"))) or "none registered"
        raise ConfigError(f"seed {seed} is a registered evaluation seed ({e.purpose}): nothing may be tuned "
                          f"on it; tune on a tuning seed ({tuning})")
