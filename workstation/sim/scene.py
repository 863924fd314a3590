"""What the simulated world contains, and how a seed turns ranges into one layout.

:class:`SceneConfig` is the user-facing description (a ``[sim]`` TOML table);
:func:`sample_layout` draws one concrete :class:`SceneLayout` from it, so the
same ``(config, seed)`` always yields the same stems, masses and positions.

Frames (see ``workstation/geometry.py``): base frame B with +Z up; the finger
frame F has +X along the finger axis to the tip. Stems hang along B's Z, a push
moves F along B's Y by ``direction``. The finger's membrane (its conic, curved
side) faces F's +Y, and the default finger pose is chosen so F's +Y leads the
push; the flat back of the half cone trails.

Why the finger meets the stems at an angle (``approach_yaw_rad_range``): the
membrane leans against the push by the cone's half-angle, ``atan((10 - 2) /
60) = 7.6 deg``; the normal force's component along the axis pushes the stem
towards the tip, friction and the stem's own stiffness hold it back (a stem
pinned at the top resists being dragged sideways like a pendulum, ~mg/depth).
Measured on the first plant (zone 3, seed 0, mu 0.5): a finger square to the
push slid the stem by ~0.07 of the finger length over the default push; the
thesis's open-loop pushes slid stems far enough to lose them off the tip
(Fig. 6.2). The thesis does not give the finger's angle to the push; here the
finger meets the stems with its tip trailing by 17-23 deg (as a plough blade
meets soil), which gives open-loop slides of 0.1-0.3 (with friction 1.0-0.3;
docs/sim.md). A yaw about the contact line changes the same lean, so it is the
handle the controllers have (tip forward holds the stem, tip back lets it
run). Nothing here was tuned to make a controller look good; the measured
sensitivity to friction and angle is in docs/sim.md.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocol.messages import PushSpec
from workstation.geometry import BASE_RADIUS_M, FINGER_LENGTH_M, TIP_RADIUS_M
from workstation.models import DEFAULT_MODEL_DIR, MANIFEST

SCENES = ("single", "cluster")

# Initial contact location s on the finger for each thesis zone (Fig. 6.1).
ZONE_S_RANGES: dict[int, tuple[float, float]] = {
    1: (0.55, 0.80),  # between the middle and the tip
    2: (0.20, 0.45),  # between the middle and the base
    3: (0.45, 0.55),  # close to the centre line
}


def _range(name: str, value: tuple[float, float], low: float, high: float) -> None:
    a, b = value
    if not (math.isfinite(a) and math.isfinite(b) and low <= a <= b <= high):
        raise ValueError(f"{name} must be (min, max) with {low} <= min <= max <= {high}, got {value}")


log = logging.getLogger(__name__)

RENDERERS = ("membrane", "analytic-v1")


def model_renderer(meta: Mapping[str, Any] | None) -> str:
    """The renderer a model folder's manifest says it was trained on (``meta.sim_renderer``);
    a folder that says nothing was trained on the membrane renderer."""
    value = (meta or {}).get("sim_renderer", "membrane")
    if value not in RENDERERS:
        raise ValueError(f"model manifest: meta.sim_renderer must be one of {RENDERERS}, got {value!r}")
    return str(value)


def folder_renderer(folder: Path) -> str:
    """The renderer the model in ``folder`` was trained on, read from its manifest without loading
    the model. A folder with no readable manifest says nothing (the membrane renderer); loading
    it refuses it anyway. A manifest naming no known renderer is a ValueError."""
    try:
        manifest = json.loads((Path(folder) / MANIFEST).read_text())
    except (OSError, ValueError):
        return model_renderer(None)
    return model_renderer(manifest.get("meta") if isinstance(manifest, dict) else None)


def shipped_renderer() -> str:
    """The renderer the shipped default model was trained on (its manifest's ``meta.sim_renderer``).

    It is the default everywhere a frame is rendered, so that the model a newcomer runs sees the
    images it knows: a model shown frames of another renderer detects no contact at all. The
    shipped folders are trained on the membrane renderer."""
    try:
        return folder_renderer(DEFAULT_MODEL_DIR)
    except ValueError as exc:  # an edited manifest must not stop every command at import
        log.warning("%s; rendering with the membrane renderer", exc)
        return "membrane"


DEFAULT_RENDERER = shipped_renderer()


@dataclass(frozen=True)
class SceneConfig:
    """One simulated scene; every ``*_range`` is sampled uniformly from ``seed``."""

    scene: str = "single"  # single | cluster (target stem + neighbours with touching berries + leaves)
    zone: int = 3  # initial contact: 1 tip side, 2 base side, 3 centre (ZONE_S_RANGES)
    direction: int = 1  # push direction along base Y (+1 / -1); stems sit on that side
    seed: int = 0  # everything random in the scene comes from this
    # Stems: green herbaceous peduncles ~2 mm thick. E of such stems is tens of MPa;
    # gravity on the berry dominates the lateral stiffness of a hanging stem anyway.
    stem_radius_m: float = 0.001  # rod radius: collision and bending (I = pi r^4 / 4)
    stem_young_pa_range: tuple[float, float] = (2.0e7, 1.0e8)  # Young's modulus E
    stem_length_m_range: tuple[float, float] = (0.12, 0.16)  # pin to berry
    # Whole rod. Bare 2 mm plant tissue of that length is ~0.5 g; 2 g keeps the berry-to-vertex
    # mass ratio numerically kind, and the thesis's stalks carried knots.
    stem_mass_kg: float = 0.002
    stem_segments: int = 14  # rod edges; the clamped-beam test holds within 15 % at this count
    stem_damping: float = 0.002  # rod bending damping (flex elasticity damping, s)
    # Where the finger meets the target stem, measured down from the pin.
    contact_depth_m_range: tuple[float, float] = (0.06, 0.09)
    # Strawberries: 20-30 g (thesis 5.2), ~28 mm across.
    berry_mass_kg_range: tuple[float, float] = (0.020, 0.030)
    berry_radius_m: float = 0.014
    # Static friction stem/berry/leaf on the membrane (elliptic cones); once a contact slips, the
    # kinetic friction is kinetic_friction_ratio x that, until it sticks again (stick-slip).
    friction: float = 0.5
    kinetic_friction_ratio: float = 0.8
    # Finger pose relative to the push: tip trailing by this yaw (see module docstring).
    approach_yaw_rad_range: tuple[float, float] = (0.30, 0.40)
    # Free travel before the membrane touches the target stem, along the push.
    approach_gap_m_range: tuple[float, float] = (0.004, 0.008)
    # Finger base (F's origin) at the start, base frame: 0.45 m in front of a Panda's base, 0.30 m up.
    finger_start_m: tuple[float, float, float] = (0.45, 0.0, 0.30)
    cluster_stems: int = 3  # stems in a cluster scene, target included (>= 3)
    cluster_leaves: int = 2  # leaves in a cluster scene
    # Suggested reference push for this scene (the bridge's default PushSpec).
    push_distance_m: float = 0.05  # along base Y, includes the approach gap
    push_duration_s: float = 2.0  # whole bang-bang profile
    # Which tactile camera draws the frames: "membrane" (the renderer of issue 18, its [renderer]
    # table) or "analytic-v1" (the first one, kept because the shipped model was trained on it;
    # workstation/sim/renderer_v1.py). Physics is the same for both. Default: the shipped model's.
    renderer: str = DEFAULT_RENDERER

    def __post_init__(self) -> None:
        if self.scene not in SCENES:
            raise ValueError(f"scene must be one of {SCENES}, got {self.scene!r}")
        if self.zone not in ZONE_S_RANGES:
            raise ValueError(f"zone must be 1, 2 or 3, got {self.zone!r}")
        if self.direction not in (-1, 1):
            raise ValueError(f"direction must be +1 or -1, got {self.direction!r}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        if not 0.0002 <= self.stem_radius_m <= 0.004:
            raise ValueError(f"stem_radius_m must be in [0.0002, 0.004], got {self.stem_radius_m}")
        _range("stem_young_pa_range", self.stem_young_pa_range, 1e5, 3e11)
        _range("stem_length_m_range", self.stem_length_m_range, 0.05, 0.4)
        _range("contact_depth_m_range", self.contact_depth_m_range, 0.02, 0.35)
        if self.contact_depth_m_range[1] >= self.stem_length_m_range[0] - self.berry_radius_m:
            raise ValueError("contact_depth_m_range must end above the berry (stem length - berry radius)")
        _range("berry_mass_kg_range", self.berry_mass_kg_range, 0.001, 0.2)
        _range("approach_yaw_rad_range", self.approach_yaw_rad_range, -0.8, 0.8)
        _range("approach_gap_m_range", self.approach_gap_m_range, 0.0, 0.05)
        if not all(math.isfinite(v) and abs(v) <= 2.0 for v in self.finger_start_m):
            raise ValueError(f"finger_start_m must be finite and within 2 m of the base, "
                             f"got {self.finger_start_m}")
        if not 0.0 < self.stem_mass_kg <= 0.05:
            raise ValueError(f"stem_mass_kg must be in (0, 0.05], got {self.stem_mass_kg}")
        if not 6 <= self.stem_segments <= 60:
            raise ValueError(f"stem_segments must be in [6, 60], got {self.stem_segments}")
        if not 0.0 <= self.stem_damping <= 1.0:
            raise ValueError(f"stem_damping must be in [0, 1], got {self.stem_damping}")
        if not 0.005 <= self.berry_radius_m <= 0.03:
            raise ValueError(f"berry_radius_m must be in [0.005, 0.03], got {self.berry_radius_m}")
        if not 0.05 <= self.friction <= 2.0:
            raise ValueError(f"friction must be in [0.05, 2], got {self.friction}")
        if not 0.3 <= self.kinetic_friction_ratio <= 1.0:
            raise ValueError(f"kinetic_friction_ratio must be in [0.3, 1], got {self.kinetic_friction_ratio}")
        if not 3 <= self.cluster_stems <= 6:
            raise ValueError(f"cluster_stems must be in [3, 6], got {self.cluster_stems}")
        if not 0 <= self.cluster_leaves <= 4:
            raise ValueError(f"cluster_leaves must be in [0, 4], got {self.cluster_leaves}")
        if self.renderer not in RENDERERS:
            raise ValueError(f"renderer must be one of {RENDERERS}, got {self.renderer!r}")
        # PushSpec validates distance and duration with its own clear message.
        self.default_push()

    def default_push(self) -> PushSpec:
        """A linear push of the suggested size in this scene's direction."""
        return PushSpec(trajectory="linear", distance_m=self.push_distance_m,
                        duration_s=self.push_duration_s, direction=self.direction)


@dataclass(frozen=True)
class StemLayout:
    """One drawn stem: pinned at ``pin_m`` (base frame), hanging straight down."""

    pin_m: tuple[float, float, float]
    length_m: float
    young_pa: float
    berry_mass_kg: float
    leaf: bool  # carries a leaf near its top


@dataclass(frozen=True)
class SceneLayout:
    """Everything ``sample_layout`` drew; stems[0] is the target stem."""

    stems: tuple[StemLayout, ...]
    finger_position_m: tuple[float, float, float]
    finger_yaw_rad: float  # yaw of F about base Z at the start
    target_s: float  # the s the first contact was aimed at


def cone_radius_m(s: float) -> float:
    """Membrane radius at stem location s (linear taper)."""
    return BASE_RADIUS_M + (TIP_RADIUS_M - BASE_RADIUS_M) * s


def sample_layout(cfg: SceneConfig) -> SceneLayout:
    """Draw the scene for ``cfg.seed``: positions, stiffness and masses."""
    rng = np.random.default_rng([cfg.seed, cfg.zone, 0 if cfg.scene == "single" else 1])

    def u(r: tuple[float, float]) -> float:
        return float(rng.uniform(r[0], r[1]))

    s0 = u(ZONE_S_RANGES[cfg.zone])
    approach = u(cfg.approach_yaw_rad_range)
    gap = u(cfg.approach_gap_m_range)
    d = cfg.direction
    # F's +Y must point along the push: yaw 0 for +1, pi for -1; then the tip trails by ``approach``.
    base_yaw = 0.0 if d > 0 else math.pi
    yaw = base_yaw - approach  # the same lean in F for either direction
    ux, uy = math.cos(yaw), math.sin(yaw)  # finger axis in B
    vx, vy = -uy, ux  # membrane normal side (F +Y) in B
    finger = cfg.finger_start_m
    # The membrane's contact line at s0 (equator of the half cone), then the stem just beyond it.
    r = cone_radius_m(s0)
    px = finger[0] + s0 * FINGER_LENGTH_M * ux + r * vx
    py = finger[1] + s0 * FINGER_LENGTH_M * uy + r * vy
    # A vertical stem at that (x, y) meets the surface there; push it out along the push by the gap.
    stem_xy = (px, py + d * (cfg.stem_radius_m + gap))
    depth = u(cfg.contact_depth_m_range)
    top_z = finger[2] + depth
    stems = [StemLayout(pin_m=(stem_xy[0], stem_xy[1], top_z), length_m=u(cfg.stem_length_m_range),
                        young_pa=u(cfg.stem_young_pa_range), berry_mass_kg=u(cfg.berry_mass_kg_range),
                        leaf=False)]
    if cfg.scene == "cluster":
        stems.extend(_neighbours(cfg, rng, stems[0], (ux, uy)))
    return SceneLayout(stems=tuple(stems), finger_position_m=finger, finger_yaw_rad=yaw, target_s=s0)


def _neighbours(cfg: SceneConfig, rng: np.random.Generator, target: StemLayout,
                axis_xy: tuple[float, float]) -> list[StemLayout]:
    """Neighbour stems whose berries hang touching the target's berry.

    The first sits ahead of the target along the push (so the pushed berry runs
    into it), the next beyond the finger's tip side, then alternating round.
    """
    out: list[StemLayout] = []
    tx, ty, tz = target.pin_m
    berry_z = tz - target.length_m
    touching = 2.0 * cfg.berry_radius_m
    # Directions (in B) from the target's berry to each neighbour's berry.
    ahead = math.atan2(cfg.direction, 0.0)
    tipward = math.atan2(axis_xy[1], axis_xy[0])
    angles = [ahead, tipward, ahead + (tipward - ahead) / 2.0, tipward + math.pi / 2.0, ahead + math.pi / 4.0]
    for i in range(cfg.cluster_stems - 1):
        a = angles[i % len(angles)] + float(rng.uniform(-0.2, 0.2))
        length = float(rng.uniform(*cfg.stem_length_m_range))
        bx = tx + touching * math.cos(a)
        by = ty + touching * math.sin(a)
        out.append(StemLayout(pin_m=(bx, by, berry_z + length), length_m=length,
                              young_pa=float(rng.uniform(*cfg.stem_young_pa_range)),
                              berry_mass_kg=float(rng.uniform(*cfg.berry_mass_kg_range)),
                              leaf=i < cfg.cluster_leaves))
    return out
