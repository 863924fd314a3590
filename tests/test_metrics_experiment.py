"""The thesis's chapter 6 metrics on hand-made stem-location sequences."""

from __future__ import annotations

import math

import numpy as np
import pytest

from workstation.experiment.metrics import GAMMA_PER_S, summarise, trial_metrics

DT = 1.0 / 60.0


def times(n: int) -> np.ndarray:
    return np.arange(n) * DT


def test_stem_held_still_scores_zero() -> None:
    m = trial_metrics(times(60), [0.5] * 60)
    assert m.contact and m.s_ref == 0.5
    assert m.max_disp == 0.0 and m.slips == 0 and m.disp_integral == 0.0 and not m.lost_contact


def test_slow_drift_is_displacement_but_no_slip() -> None:
    # half of gamma's rate for one second: displacement, no slip
    n = 61
    rise = 0.5 * GAMMA_PER_S
    s = 0.5 + rise * times(n) / times(n)[-1]
    m = trial_metrics(times(n), s)
    assert m.max_disp == pytest.approx(rise)
    assert m.slips == 0
    assert m.disp_integral == pytest.approx(0.5 * rise * 1.0, rel=1e-9)  # triangle under |s - s_ref|
    # twice gamma's rate: every step is a slip
    fast = trial_metrics(times(n), 0.5 + 2 * GAMMA_PER_S * times(n))
    assert fast.slips == n - 1


def test_each_sudden_jump_is_one_slip() -> None:
    s = [0.5] * 10 + [0.6] * 10 + [0.45] * 10  # two jumps, 6 and 9 per second
    m = trial_metrics(times(30), s)
    assert m.slips == 2
    assert m.max_disp == pytest.approx(0.15)
    # a jump just under gamma is not a slip, just over is
    under = trial_metrics(times(3), [0.5, 0.5 + 0.99 * GAMMA_PER_S * DT, 0.5 + 0.99 * GAMMA_PER_S * DT])
    over = trial_metrics(times(3), [0.5, 0.5 + 1.01 * GAMMA_PER_S * DT, 0.5 + 1.01 * GAMMA_PER_S * DT])
    assert (under.slips, over.slips) == (0, 1)


def test_frames_before_first_contact_are_ignored() -> None:
    s = [None] * 20 + [0.3] * 40
    m = trial_metrics(times(60), s, action_rad_s=[1.0] * 20 + [0.0] * 40)
    assert m.first_contact_s == pytest.approx(20 * DT)
    assert m.s_ref == 0.3 and m.max_disp == 0.0 and m.slips == 0
    assert m.action_integral == 0.0  # actions before contact do not count
    assert m.frames_in_contact == 40


def test_losing_the_stem_is_counted_and_held_at_its_last_place() -> None:
    s = [0.5] * 30 + [0.8] + [None] * 29
    m = trial_metrics(times(60), s)
    assert m.lost_contact
    assert m.max_disp == pytest.approx(0.3)
    # |0.8 - 0.5| held from frame 30 to 59, plus the half-step ramp into it
    assert m.disp_integral == pytest.approx(0.3 * 29 * DT + 0.5 * 0.3 * DT)


def test_single_frame_flicker_is_neither_a_loss_nor_a_slip() -> None:
    s: list[float | None] = [0.5] * 10 + [None] + [0.55] * 10
    m = trial_metrics(times(21), s)
    assert not m.lost_contact
    assert m.slips == 0  # no two consecutive in-contact frames straddle the jump
    assert m.max_disp == pytest.approx(0.05)


def test_action_integral_is_area_under_the_magnitude() -> None:
    m = trial_metrics(times(60), [0.5] * 60, action_rad_s=[0.2, -0.2] * 30)
    assert m.action_integral == pytest.approx(0.2 * 60 * DT)


def test_no_contact_at_all() -> None:
    m = trial_metrics(times(10), [None] * 10)
    assert not m.contact and m.max_disp == 0.0 and m.slips == 0 and not m.lost_contact
    assert all(math.isfinite(v) for v in (m.disp_integral, m.action_integral))


def test_bad_input_is_refused() -> None:
    with pytest.raises(ValueError, match="one length"):
        trial_metrics(times(3), [0.5, 0.5])
    with pytest.raises(ValueError, match="increasing"):
        trial_metrics([0.0, 0.0, 0.1], [0.5, 0.5, 0.5])
    with pytest.raises(ValueError, match="finite"):
        trial_metrics(times(2), [0.5, 0.5], action_rad_s=[0.0, math.nan])


def test_summary_is_mean_and_population_std() -> None:
    s = summarise([1.0, 3.0])
    assert (s.mean, s.std) == (2.0, 1.0)
    assert s.fmt(1) == "2.0 ± 1.0"
