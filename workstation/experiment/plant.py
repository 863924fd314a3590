"""The simulated plant the trials run on, and its variants for a robustness sweep.

The scene (:class:`workstation.sim.scene.SceneConfig`, the ``[sim]`` fields) and the tactile
renderer (:class:`workstation.sim.renderer.RendererConfig`, ``[renderer]``) take their defaults
unless ``experiment --config`` has ``[sim]`` / ``[renderer]`` tables, laid over them key by key.
A sweep, ``--sweep sim.friction=0.3,0.6,1.0`` (repeatable), runs the whole selection once per
value, one field at a time, everything else as the base plant; any field of either dataclass
may be named, so the sweep follows whatever fields the plant has. A ``(min, max)`` range field
takes ``lo:hi`` or one number (the range collapsed to it: ``sim.approach_yaw_rad_range=0.2``).
The fields every trial sets itself (scene, zone, direction, seed) cannot be overridden.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocol.settings import ConfigError, from_table, load_toml, section

TABLES = ("sim", "renderer")
PER_TRIAL = ("scene", "zone", "direction", "seed")  # SceneConfig fields the trial itself sets
MAX_VALUES = 12  # values one swept field may take


def _classes() -> dict[str, type[Any]]:
    from workstation.sim.renderer import RendererConfig
    from workstation.sim.scene import SceneConfig

    return {"sim": SceneConfig, "renderer": RendererConfig}


@dataclass(frozen=True)
class Plant:
    """Overrides of the scene and renderer defaults; ``label`` names a sweep variant ("" = base)."""

    sim: tuple[tuple[str, Any], ...] = ()
    renderer: tuple[tuple[str, Any], ...] = ()
    label: str = ""

    def scene_config(self, scene: str, zone: int, direction: int, seed: int) -> Any:
        from workstation.sim.scene import SceneConfig

        return SceneConfig(**dict(self.sim), scene=scene, zone=zone, direction=direction, seed=seed)

    def renderer_config(self) -> Any:
        """The renderer's config, or None when nothing overrides its defaults."""
        from workstation.sim.renderer import RendererConfig

        return RendererConfig(**dict(self.renderer)) if self.renderer else None

    def with_value(self, table: str, name: str, value: Any, label: str) -> Plant:
        items = dict(getattr(self, table))
        items[name] = value
        if table == "sim":
            return Plant(tuple(items.items()), self.renderer, label)
        return Plant(self.sim, tuple(items.items()), label)


def _checked(table: str, values: dict[str, Any], where: str) -> dict[str, Any]:
    """``values`` coerced to the dataclass's field types and validated by building it once."""
    cls = _classes()[table]
    bad = sorted(set(values) & set(PER_TRIAL)) if table == "sim" else []
    if bad:
        raise ConfigError(f"{where}: {', '.join(bad)} are set by each trial, not by [sim]")
    probe = dict(values)
    if table == "sim":
        probe.update(scene="single", zone=3, direction=1, seed=0)
    built = from_table(cls, probe, where)
    return {k: getattr(built, k) for k in values}


def base_plant(config: Path | None) -> Plant:
    """The ``[sim]`` and ``[renderer]`` tables of ``config`` (the defaults when None or absent)."""
    if config is None:
        return Plant()
    data = load_toml(config)
    tables = {t: _checked(t, section(data, t, str(config)), f"{config} [{t}]") for t in TABLES}
    return Plant(tuple(tables["sim"].items()), tuple(tables["renderer"].items()))


def _scalar(text: str) -> Any:
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    if text in ("true", "false"):
        return text == "true"
    return text


def _value(text: str, annotation: Any) -> Any:
    """One sweep value as TOML would give it: a number, true/false, a string, or lo:hi for a pair."""
    if typing.get_origin(annotation) is tuple:
        parts = text.split(":")
        if len(parts) == 1:
            return [_scalar(text)] * len(typing.get_args(annotation))
        return [_scalar(p) for p in parts]
    return _scalar(text)


def parse_sweep(spec: str) -> tuple[str, str, list[Any]]:
    """``TABLE.FIELD=V1,V2,...`` -> (table, field, checked values); ConfigError on anything else."""
    where = f"--sweep {spec!r}"
    key, sep, rest = spec.partition("=")
    table, dot, name = key.strip().partition(".")
    if not sep or not dot or table not in TABLES or not name:
        raise ConfigError(f"{where}: expected TABLE.FIELD=V1,V2,... with TABLE one of {', '.join(TABLES)}")
    cls = _classes()[table]
    hints = typing.get_type_hints(cls)
    if name not in {f.name for f in dataclasses.fields(cls)}:
        raise ConfigError(f"{where}: {cls.__name__} has no field {name!r}; fields: "
                          f"{', '.join(f.name for f in dataclasses.fields(cls))}")
    texts = [t.strip() for t in rest.split(",") if t.strip()]
    if not texts or len(texts) > MAX_VALUES or len(set(texts)) != len(texts):
        raise ConfigError(f"{where}: give 1-{MAX_VALUES} distinct comma-separated values")
    values = [_checked(table, {name: _value(t, hints[name])}, where)[name] for t in texts]
    return table, name, values


def _label(table: str, name: str, value: Any) -> str:
    shown = ":".join(f"{v:g}" for v in value) if isinstance(value, tuple) else (
        f"{value:g}" if isinstance(value, float) else str(value))
    return f"{table}.{name}={shown}"


def sweep_plants(base: Plant, specs: list[str]) -> list[Plant]:
    """One plant per value of every swept field, each otherwise the base plant, in the order given."""
    plants: list[Plant] = []
    for spec in specs:
        table, name, values = parse_sweep(spec)
        plants += [base.with_value(table, name, v, _label(table, name, v)) for v in values]
    labels = [p.label for p in plants]
    if len(set(labels)) != len(labels):
        raise ConfigError(f"--sweep: a value is swept twice ({', '.join(labels)})")
    return plants


def model_plant(plant: Plant, models: Any) -> Plant:
    """``plant`` rendering what the stack's model was trained on (its manifest's
    ``meta.sim_renderer``), unless its ``[sim]`` table already says which renderer: a model shown
    another renderer's frames detects no contact at all. ``models`` without a bundle (no model
    folder): ``plant`` as it is."""
    from workstation.sim.cameras import model_renderer

    bundle = getattr(getattr(models, "predictor", None), "bundle", None)
    if bundle is None or "renderer" in dict(plant.sim):
        return plant
    return plant.with_value("sim", "renderer", model_renderer(bundle.meta), plant.label)
