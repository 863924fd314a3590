"""Predictive functional control on a learned forecast of the controller's own turn.

The thesis's law (eq. 4.1-4.2) reads a forecast of the *uncorrected* future; on the membrane
plant even a perfect one is level with PD (docs/experiments.md, "Results"). What the wrist's
turn does to the stem shows only 0.3-0.6 s ahead, so a law that plans its action needs a
forecast conditioned on that action. This module is that law and that forecast:

- :class:`TurnModel` (the model folder's ``turn.json``): per frame k = 1..H ahead,

      s_{t+k} - s_t = w_k . phi + u (v_k . phi),
      phi = (1, e_t, v_t, s_ref - 0.5, mean g A over the last 6 / 6-18 / 18-36 steps),

  the drift and the gain of a turn u held from now, each linear in what the controller has:
  the CLM's error e_t = s_t - s_ref and velocity v_t = (s_t - s_{t-2}) / 2T, the first-contact
  location and the turns g A it commanded (g the stem-shift sign). With ``residual`` the held
  turn rides on PD's command (the model was fitted on pushes where it did), else it replaces
  it. Fitted by ``tfm-workstation train turn`` (workstation/learning/turn.py) on pushes that
  hold random turns, labelled by the CLM's readings: never the simulator's truth.
- :class:`PFC` (``kind = "pfc"``): Richalet's predictive functional control. Every
  ``pfc_every`` steps in contact it tries the residual rates ``pfc_candidates`` held from now,
  takes the one whose predicted error e_k(u) = e_t + (s_{t+k} - s_t) is closest at the
  coincidence points ``pfc_points`` to a reference trajectory e_t exp(-t_k / tau) that brings
  the error back with time constant ``pfc_tau_s``, plus ``pfc_rate_weight`` times the squared
  predicted slide per frame, refined by a parabola through the best candidate and its
  neighbours; the choice is held between. Its ablations: the turn's gain at the fit's mean
  state for every state (``pfc-fixed-gain``), no drift forecast (``pfc-no-drift``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from workstation.control.config import PFC_ABLATIONS, ControllerConfig
from workstation.control.controllers import PD, ControlInput, Controller, ControlOutput

F64 = npt.NDArray[np.float64]

TURN_FILE = "turn.json"
TURN_FORMAT = 1
FEATURES = ("one", "e_t", "v_t", "s_ref - 0.5", "gA 0-6", "gA 6-18", "gA 18-36")
HISTORY_BINS = ((0, 6), (6, 18), (18, 36))  # steps before now, for the means of g A
HISTORY_STEPS = HISTORY_BINS[-1][1]


def features(e_t: float, v_t: float, s_ref: float, commanded: Sequence[float]) -> F64:
    """phi of the module docstring; ``commanded`` the g A of past steps, oldest first."""
    past = np.asarray(list(commanded)[::-1], float)  # past[j] = g A(t - 1 - j)
    means = [float(np.mean(past[a:b])) if len(past) > a else 0.0 for a, b in HISTORY_BINS]
    return np.array([1.0, e_t, v_t, s_ref - 0.5, *means])


def design_row(phi: F64, u: float) -> F64:
    """The least-squares row of one sample: the drift's features, then the gain's times u."""
    return np.concatenate([phi, u * phi])


class TurnModelError(ValueError):
    """A turn.json that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class TurnModel:
    """The forecast of a held turn (module docstring). ``weights[k - 1]`` is (w_k, v_k)."""

    weights: F64  # (H, 2 len(FEATURES))
    mean_phi: F64  # (len(FEATURES),) the fit's mean state (the fixed-gain ablation)
    residual: bool  # the held turn rides on PD's command
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(FEATURES)
        if self.weights.ndim != 2 or self.weights.shape[1] != 2 * n or len(self.weights) < 1:
            raise TurnModelError(f"weights must be (horizon, {2 * n}), got {self.weights.shape}")
        if self.mean_phi.shape != (n,):
            raise TurnModelError(f"mean_phi must have {n} entries, got {self.mean_phi.shape}")
        if not (np.all(np.isfinite(self.weights)) and np.all(np.isfinite(self.mean_phi))):
            raise TurnModelError("weights and mean_phi must be finite")

    @property
    def horizon(self) -> int:
        return len(self.weights)

    def forecast(self, e_t: float, v_t: float, s_ref: float, commanded: Sequence[float],
                 ablation: str = "none") -> tuple[F64, F64]:
        """(A, B), the predicted error e_k(u) = A_k + u B_k for k = 1..H, u in stem units (g A)."""
        phi = features(e_t, v_t, s_ref, commanded)
        n = len(phi)
        drift = np.zeros(self.horizon) if ablation == "no-drift" else self.weights[:, :n] @ phi
        gain = self.weights[:, n:] @ (self.mean_phi if ablation == "fixed-gain" else phi)
        return e_t + drift, gain

    def to_json(self) -> str:
        return json.dumps({"format": TURN_FORMAT, "features": list(FEATURES), "residual": self.residual,
                           "weights": self.weights.tolist(), "mean_phi": self.mean_phi.tolist(),
                           "meta": self.meta}, indent=1) + "\n"

    @classmethod
    def from_json(cls, text: str, where: str = "turn.json") -> TurnModel:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise TurnModelError(f"{where}: not valid JSON: {exc}") from None
        if not isinstance(data, dict) or data.get("format") != TURN_FORMAT:
            raise TurnModelError(f"{where}: expected a turn model of format {TURN_FORMAT}")
        if data.get("features") != list(FEATURES):
            raise TurnModelError(f"{where}: features {data.get('features')!r}, this code has "
                                 f"{list(FEATURES)}")
        try:
            return cls(np.asarray(data["weights"], float), np.asarray(data["mean_phi"], float),
                       bool(data["residual"]), dict(data.get("meta") or {}))
        except (KeyError, TypeError, ValueError) as exc:
            raise TurnModelError(f"{where}: {exc}") from None

    @classmethod
    def load(cls, path: Path) -> TurnModel:
        return cls.from_json(path.read_text(), str(path))


def parabola_min(u: F64, cost: F64) -> float:
    """The grid's best u, moved to the vertex of the parabola through it and its two neighbours
    when that is a minimum between them (the grid's ends are kept as they are)."""
    i = int(np.argmin(cost))
    if i == 0 or i == len(u) - 1:
        return float(u[i])
    x, y = u[i - 1:i + 2], cost[i - 1:i + 2]
    a, b, _ = np.polyfit(x, y, 2)
    if a <= 0:
        return float(u[i])
    return float(np.clip(-b / (2 * a), x[0], x[2]))


@dataclass
class PFC(Controller):
    """Predictive functional control on a :class:`TurnModel` (module docstring)."""

    name: str = "pfc"
    turn: TurnModel | None = None
    ablation: str = "none"
    choices: int = field(init=False, default=0)  # plans made (a diagnostic)
    _pd: PD = field(init=False)
    _s: list[float] = field(init=False, default_factory=list)  # s_t per step in contact
    _commanded: list[float] = field(init=False, default_factory=list)  # g A per step in contact
    _held: float = field(init=False, default=0.0)  # the planned residual, in stem units (g u)
    _n: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.turn is None:
            raise ValueError("the pfc controller needs the model folder's turn model "
                             "(train one: tfm-workstation train turn)")
        points = self.config.pfc_points
        if max(points) > self.turn.horizon:
            raise ValueError(f"pfc_points reach {max(points)} frames; the turn model's horizon is "
                             f"{self.turn.horizon}")
        self._pd = PD(self.config)
        self._grid = np.array(sorted(self.config.pfc_candidates), float)
        self._idx = np.array(points, int) - 1

    def reset(self) -> None:
        super().reset()
        self._pd.reset()
        self._forget()

    def _forget(self) -> None:
        self._s, self._commanded, self._held, self._n = [], [], 0.0, 0

    def step(self, inp: ControlInput) -> ControlOutput:
        assert self.turn is not None
        pd = self._pd.step(inp) if self.turn.residual else None  # PD's history runs alongside
        if not inp.in_contact or inp.s_t is None or inp.s_ref is None:
            self._limiter.reset(inp.t_s)
            self._forget()
            return ControlOutput(0.0, 0.0, (), False)
        self._s.append(inp.s_t)
        if self._n % self.config.pfc_every == 0:
            self._held = self._plan(inp)
        self._n += 1
        raw = inp.sign * self._held + (pd.raw_rad_s if pd is not None else 0.0)
        if not math.isfinite(raw):
            raw = 0.0
        action = self._limiter(raw, inp.t_s)
        self._commanded.append(inp.sign * action)
        del self._commanded[:-HISTORY_STEPS], self._s[:-3]
        return ControlOutput(action, raw, (inp.s_t - inp.s_ref,), True)

    def observe(self, inp: ControlInput, action_rad_s: float) -> None:
        """A step in contact on which another law commanded ``action_rad_s`` (a routine that hands
        over to held turns): keep the history the forecast reads true to what was sent."""
        if inp.in_contact and inp.s_t is not None:
            self._s.append(inp.s_t)
            self._commanded.append(inp.sign * action_rad_s)
            del self._commanded[:-HISTORY_STEPS], self._s[:-3]
            self._n = 0  # plan afresh on the next step of its own
            self._limiter.last_rad_s, self._limiter.last_t_s = action_rad_s, inp.t_s

    def _plan(self, inp: ControlInput) -> float:
        """The held residual g u for the next ``pfc_every`` steps; the last one until the
        CLM's velocity is known (two steps into contact)."""
        assert self.turn is not None and inp.s_t is not None and inp.s_ref is not None
        if len(self._s) < 3:
            return self._held
        c = self.config
        v_t = (self._s[-1] - self._s[-3]) / (2 * inp.period_s)
        e_t = inp.s_t - inp.s_ref
        a, b = self.turn.forecast(e_t, v_t, inp.s_ref, self._commanded, self.ablation)
        target = e_t * np.exp(-(self._idx + 1) * inp.period_s / c.pfc_tau_s)
        last = int(self._idx[-1]) + 1
        cost = np.empty(len(self._grid))
        for i, u in enumerate(self._grid):
            e = (a + u * b)[:last]
            slide = np.diff(np.concatenate([[e_t], e]))
            cost[i] = np.sum((e[self._idx] - target) ** 2) + c.pfc_rate_weight * np.sum(slide ** 2)
        self.choices += 1
        return parabola_min(self._grid, cost)


def make_pfc(config: ControllerConfig, turn: TurnModel | None) -> PFC:
    if config.kind not in PFC_ABLATIONS:
        raise ValueError(f"not a pfc kind: {config.kind!r}")
    return PFC(config, name=config.kind, turn=turn, ablation=PFC_ABLATIONS[config.kind])
