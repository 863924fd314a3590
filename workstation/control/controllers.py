"""The three residual yaw-rate controllers: open loop, reactive PD, d-FPC; and d-FPC's ablations
(the fourth, PFC on the folder's turn model, is workstation/control/pfc.py).

Every controller maps one :class:`ControlInput` (the stem location now, the
reference, the predicted locations over the horizon) to a residual yaw rate
A_t about the contact line, which the bridge adds to the reference push.

Sign. The thesis's law ``a_res = -sum(kp e + kd de/dt)`` is written for a
positive error (stem drifting towards the tip) to be met by a rotation that
moves it back. Which yaw direction does that depends on the geometry: with the
finger axis x (base frame) and the push direction d, a yaw dtheta about base Z
at the pivot moves the stem along the finger by ``ds ~ -d . (z x x) dtheta`` (the
stem, held back by its own stiffness, slides towards whichever end trails).
``g = sign(ds/dtheta)`` and ``A_t = g * a_res``; ``stem_shift_sign`` in the
config fixes g when the geometry is known otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from workstation.control.config import PFC_KINDS, RESOLVED_DERIVATIVES, ControllerConfig
from workstation.geometry import quat_to_matrix

if TYPE_CHECKING:
    from workstation.control.pfc import TurnModel

F64 = npt.NDArray[np.float64]

# The tactile camera's nominal rate: the horizon's step before the measured frame period is
# known, and the frame whose worth of acceleration the first command may use.
NOMINAL_FRAME_RATE_HZ = 60.0


def stem_shift_sign(orientation_xyzw: npt.ArrayLike, push_direction: int) -> float:
    """+1 when a positive yaw about base Z moves the stem towards the finger tip, else -1."""
    x_axis = quat_to_matrix(orientation_xyzw)[:, 0]
    d = np.array([0.0, float(push_direction), 0.0])
    ds_dtheta = -float(np.dot(d, np.cross([0.0, 0.0, 1.0], x_axis)))
    return 1.0 if ds_dtheta >= 0.0 else -1.0


@dataclass(frozen=True)
class ControlInput:
    """What a controller sees for one frame."""

    t_s: float  # the frame's capture time, seconds on one monotone clock
    in_contact: bool
    s_t: float | None  # stem location now (CLM on the actual frame)
    s_ref: float | None  # location at first contact
    s_hat: F64 | None  # (h,) predicted locations over the horizon; None if unavailable
    sign: float = 1.0  # g = sign(ds/dtheta), see the module docstring
    period_s: float = 1.0 / NOMINAL_FRAME_RATE_HZ  # spacing of the horizon's steps (the frame period)


@dataclass(frozen=True)
class ControlOutput:
    action_rad_s: float  # A_t after saturation and rate limiting
    raw_rad_s: float  # the law's value before the limits
    error: tuple[float, ...] = ()  # e as the controller used it
    active: bool = False  # the law acted (in contact, inputs available)


@dataclass
class _Limiter:
    """Saturation and rate limit on A_t, shared by every controller."""

    max_rate_rad_s: float
    max_accel_rad_s2: float
    last_rad_s: float = 0.0
    last_t_s: float | None = None

    def __call__(self, value: float, t_s: float) -> float:
        value = max(-self.max_rate_rad_s, min(self.max_rate_rad_s, value))
        if self.last_t_s is not None and t_s > self.last_t_s:
            step = self.max_accel_rad_s2 * (t_s - self.last_t_s)
            value = max(self.last_rad_s - step, min(self.last_rad_s + step, value))
        elif self.last_t_s is not None:
            value = self.last_rad_s  # no time passed: no change allowed
        else:
            # The first command may not jump further than one nominal frame's worth either.
            step = self.max_accel_rad_s2 / NOMINAL_FRAME_RATE_HZ
            value = max(-step, min(step, value))
        self.last_rad_s, self.last_t_s = value, t_s
        return value

    def reset(self, t_s: float | None = None) -> None:
        self.last_rad_s, self.last_t_s = 0.0, t_s


@dataclass
class Controller:
    """Base: open loop (A_t = 0 always); subclasses implement :meth:`law`."""

    config: ControllerConfig
    name: str = "open-loop"
    needs_prediction: bool = False
    _limiter: _Limiter = field(init=False)
    _prev_error: F64 | None = field(init=False, default=None)
    _prev_t_s: float | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        self._limiter = _Limiter(self.config.max_rate_rad_s, self.config.max_accel_rad_s2)

    def reset(self) -> None:
        self._limiter.reset()
        self._prev_error, self._prev_t_s = None, None

    def error(self, inp: ControlInput) -> F64 | None:
        return None

    def gains(self, n: int) -> tuple[F64, F64]:
        return np.zeros(n), np.zeros(n)

    def derivative(self, e: F64, inp: ControlInput) -> F64:
        """de/dt by the finite difference against the previous step's error (zero at first)."""
        if self._prev_error is not None and self._prev_t_s is not None \
                and self._prev_error.shape == e.shape:
            dt = inp.t_s - self._prev_t_s
            if 0.0 < dt <= self.config.max_derivative_dt_s:
                return np.asarray((e - self._prev_error) / dt, float)
        return np.zeros_like(e)

    def step(self, inp: ControlInput) -> ControlOutput:
        e = self.error(inp) if inp.in_contact else None
        if e is None:
            # No law to apply: command zero at once (no rate limit on stopping) and forget
            # the derivative history so a later contact starts clean.
            self._prev_error, self._prev_t_s = None, None
            self._limiter.reset(inp.t_s)
            return ControlOutput(0.0, 0.0, (), False)
        de = self.derivative(e, inp)
        self._prev_error, self._prev_t_s = e, inp.t_s
        kp, kd = self.gains(len(e))
        a_res = -float(np.sum(kp * e + kd * de))
        raw = inp.sign * a_res
        if not math.isfinite(raw):
            raw = 0.0
        return ControlOutput(self._limiter(raw, inp.t_s), raw, tuple(float(v) for v in e), True)


@dataclass
class OpenLoop(Controller):
    """The reference push only: A_t = 0."""


@dataclass
class PD(Controller):
    """Reactive tactile servo (thesis 4.5): PD on e = s_t - s_ref."""

    name: str = "pd"

    def error(self, inp: ControlInput) -> F64 | None:
        if inp.s_t is None or inp.s_ref is None:
            return None
        return np.array([inp.s_t - inp.s_ref])

    def gains(self, n: int) -> tuple[F64, F64]:
        return np.array([self.config.pd_kp]), np.array([self.config.pd_kd])


@dataclass
class DFPC(Controller):
    """d-FPC (thesis eq. 4.1-4.2) on the predicted locations over the horizon."""

    name: str = "dfpc"
    needs_prediction: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.config.dfpc_derivative not in RESOLVED_DERIVATIVES:
            # "auto" depends on the model folder: workstation.control.stack resolves it once.
            raise ValueError(f"d-FPC needs dfpc_derivative {' or '.join(RESOLVED_DERIVATIVES)}, got "
                             f"{self.config.dfpc_derivative!r}: build it with workstation.control.stack")

    def error(self, inp: ControlInput) -> F64 | None:
        base = inp.s_ref if self.config.dfpc_reference == "first-contact" else inp.s_t
        if inp.s_hat is None or base is None or len(inp.s_hat) == 0:
            return None
        return np.asarray(inp.s_hat, float) - base  # e_i = s_hat_i - s_t, i = 1..h (eq. 4.1)

    def gains(self, n: int) -> tuple[F64, F64]:
        kp, kd = self.config.gains(n)
        return np.asarray(kp, float), np.asarray(kd, float)

    def derivative(self, e: F64, inp: ControlInput) -> F64:
        """``time``: as PD, e_i now against e_i a step ago. ``horizon``: the predicted rate along
        the horizon, (s_hat_{i+1} - s_hat_i) / period (the first step takes the second's), which
        comes from one prediction and not from two readings of the CLM."""
        if self.config.dfpc_derivative == "time" or len(e) < 2:
            return super().derivative(e, inp)
        return predicted_rate(e, inp.period_s)


def predicted_rate(s_hat: npt.ArrayLike, period_s: float) -> F64:
    """The predicted rate at each horizon step i = 1..h, (s_hat_{i+1} - s_hat_i) / period, the
    first step taking the second's (d-FPC's ``horizon`` derivative); zeros when h < 2."""
    s = np.asarray(s_hat, float)
    if s.size < 2:
        return np.zeros_like(s)
    rate = np.diff(s) / period_s
    return np.concatenate([rate[:1], rate])


# The ablations of d-FPC (docs/experiments.md, "Ablations"). Each reads the s_hat d-FPC reads
# and keeps one part of what d-FPC makes of it, so that a row beside d-FPC's shows what that
# part adds: the predicted drift (in d-FPC's P term), the predicted rate (its D term, with the
# ``horizon`` derivative), or only the present velocity estimate the rate starts from.


@dataclass
class PDRate(Controller):
    """"No prediction": PD's law and gains on e = s_t - s_ref, its derivative the velocity
    estimate d-FPC's D term starts from, the predicted rate at the first horizon step
    (:func:`predicted_rate`), in place of the CLM's finite difference. Nothing about where
    the stem goes later enters."""

    name: str = "pd-rate"
    needs_prediction: bool = True

    def error(self, inp: ControlInput) -> F64 | None:
        if inp.s_t is None or inp.s_ref is None or inp.s_hat is None or len(inp.s_hat) == 0:
            return None
        return np.array([inp.s_t - inp.s_ref])

    def gains(self, n: int) -> tuple[F64, F64]:
        return np.array([self.config.pd_kp]), np.array([self.config.pd_kd])

    def derivative(self, e: F64, inp: ControlInput) -> F64:
        assert inp.s_hat is not None  # error() said so
        return predicted_rate(inp.s_hat, inp.period_s)[:1]


@dataclass
class RateOnly(Controller):
    """"Rate only": d-FPC's gains over the horizon, P on the present error s_t - s_ref at every
    step (no predicted drift), D the predicted rate at each step: sum_i kp_i (s_t - s_ref) +
    kd_i rate_i. The P term is against s_ref whatever ``dfpc_reference`` says (against s_t
    it would be zero)."""

    name: str = "dfpc-rate"
    needs_prediction: bool = True

    def error(self, inp: ControlInput) -> F64 | None:
        if inp.s_t is None or inp.s_ref is None or inp.s_hat is None or len(inp.s_hat) == 0:
            return None
        return np.full(len(inp.s_hat), inp.s_t - inp.s_ref)

    def gains(self, n: int) -> tuple[F64, F64]:
        kp, kd = self.config.gains(n)
        return np.asarray(kp, float), np.asarray(kd, float)

    def derivative(self, e: F64, inp: ControlInput) -> F64:
        assert inp.s_hat is not None
        return predicted_rate(inp.s_hat, inp.period_s)


@dataclass
class PredictionOnly(Controller):
    """"Prediction only": d-FPC's P term on the predicted drift (e_i = s_hat_i - s_ref, or - s_t
    with ``dfpc_reference = "current"``) with d-FPC's gains, and for D the velocity PD uses,
    the CLM's finite difference ds_t/dt between two control steps, the same at every step:
    no predicted rate."""

    name: str = "dfpc-pred"
    needs_prediction: bool = True
    _prev_s_t: float | None = field(init=False, default=None)

    def error(self, inp: ControlInput) -> F64 | None:
        base = inp.s_ref if self.config.dfpc_reference == "first-contact" else inp.s_t
        if inp.s_hat is None or base is None or inp.s_t is None or len(inp.s_hat) == 0:
            return None
        return np.asarray(inp.s_hat, float) - base

    def gains(self, n: int) -> tuple[F64, F64]:
        kp, kd = self.config.gains(n)
        return np.asarray(kp, float), np.asarray(kd, float)

    def derivative(self, e: F64, inp: ControlInput) -> F64:
        assert inp.s_t is not None
        rate = 0.0
        # _prev_error is None after a reset or a step without the law: no previous reading.
        if self._prev_error is not None and self._prev_t_s is not None and self._prev_s_t is not None:
            dt = inp.t_s - self._prev_t_s
            if 0.0 < dt <= self.config.max_derivative_dt_s:
                rate = (inp.s_t - self._prev_s_t) / dt
        self._prev_s_t = inp.s_t
        return np.full_like(e, rate)


_LAWS: dict[str, type[Controller]] = {"pd": PD, "dfpc": DFPC, "pd-rate": PDRate, "dfpc-rate": RateOnly,
                                      "dfpc-pred": PredictionOnly}


def make_controller(config: ControllerConfig, turn: TurnModel | None = None) -> Controller:
    """The law of ``config.kind``; the pfc kinds plan with ``turn``, the folder's turn model."""
    if config.kind in PFC_KINDS:
        from workstation.control.pfc import make_pfc

        return make_pfc(config, turn)
    return _LAWS.get(config.kind, OpenLoop)(config)
