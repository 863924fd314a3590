"""Controllers on scripted stem trajectories, contact detection and the control loop."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from protocol.messages import PushSpec, RobotState
from protocol.settings import ConfigError
from workstation.control.config import ContactConfig, ControllerConfig, load_control_config
from workstation.control.contact import ContactTracker, displacement_score
from workstation.control.controllers import DFPC, PD, ControlInput, OpenLoop, stem_shift_sign
from workstation.control.loop import ControlLoop, Event, FrameInput, PredictionRequest, SHatPrediction
from workstation.geometry import quat_from_axis_angle

WIDE = dict(max_rate_rad_s=100.0, max_accel_rad_s2=1e6)  # limits out of the way of the law
TIME = dict(dfpc_derivative="time")  # what workstation.control.stack resolves "auto" to without a drift head


def script(n: int, start: int, rate: float) -> np.ndarray:
    """The stem sits at 0.5, then drifts towards the tip by ``rate`` per frame from ``start``."""
    k = np.arange(n + 20)
    return 0.5 + rate * np.clip(k - start, 0, None)


def test_pd_law_on_a_hand_computed_case() -> None:
    pd = PD(ControllerConfig(kind="pd", pd_kp=5.0, pd_kd=0.1, **WIDE))
    a = pd.step(ControlInput(0.0, True, 0.6, 0.5, None, sign=1.0))
    assert a.raw_rad_s == pytest.approx(-5.0 * 0.1)  # no derivative on the first step
    b = pd.step(ControlInput(0.1, True, 0.62, 0.5, None, sign=1.0))
    assert b.raw_rad_s == pytest.approx(-(5.0 * 0.12 + 0.1 * 0.02 / 0.1))
    c = pd.step(ControlInput(0.2, True, 0.62, 0.5, None, sign=-1.0))
    assert c.raw_rad_s == pytest.approx(+5.0 * 0.12)  # the geometry sign flips A_t


def test_dfpc_law_eq_4_1_4_2() -> None:
    cfg = ControllerConfig(kind="dfpc", dfpc_kp=(1.0, 2.0, 3.0), dfpc_kd=(0.0, 0.0, 0.5), **WIDE, **TIME)
    ctl = DFPC(cfg)
    s_hat = np.array([0.51, 0.53, 0.56])
    a = ctl.step(ControlInput(0.0, True, 0.5, 0.45, s_hat, sign=1.0))
    assert a.error == pytest.approx((0.01, 0.03, 0.06))  # e_i = s_hat_i - s_t
    assert a.raw_rad_s == pytest.approx(-(0.01 + 0.06 + 0.18))
    b = ctl.step(ControlInput(0.1, True, 0.5, 0.45, s_hat + np.array([0, 0, 0.02]), sign=1.0))
    assert b.raw_rad_s == pytest.approx(-(0.01 + 0.06 + 3 * 0.08 + 0.5 * 0.02 / 0.1))
    ref = DFPC(ControllerConfig(kind="dfpc", dfpc_kp=(1.0,), dfpc_kd=(0.0,),
                                dfpc_reference="first-contact", **WIDE, **TIME))
    c = ref.step(ControlInput(0.0, True, 0.5, 0.45, s_hat, sign=1.0))
    assert c.error == pytest.approx((0.06, 0.08, 0.11))  # against s_ref


def test_dfpc_horizon_derivative_is_the_predicted_rate() -> None:
    """dfpc_derivative = "horizon": de_i/dt is (s_hat_{i+1} - s_hat_i) / period, the first
    step taking the second's; it needs no previous step and ignores how the prediction moved."""
    cfg = ControllerConfig(kind="dfpc", dfpc_kp=(0.0,), dfpc_kd=(1.0, 2.0, 3.0), dfpc_derivative="horizon",
                           dfpc_reference="first-contact", **WIDE)
    ctl = DFPC(cfg)
    s_hat = np.array([0.51, 0.53, 0.56])
    a = ctl.step(ControlInput(0.0, True, 0.5, 0.45, s_hat, sign=1.0, period_s=0.1))
    assert a.raw_rad_s == pytest.approx(-(1.0 * 0.2 + 2.0 * 0.2 + 3.0 * 0.3))
    b = ctl.step(ControlInput(0.1, True, 0.5, 0.45, s_hat + 0.05, sign=1.0, period_s=0.1))
    assert b.raw_rad_s == pytest.approx(a.raw_rad_s)  # a shifted prediction has the same rate
    with pytest.raises(ValueError, match="dfpc_derivative"):
        ControllerConfig(dfpc_derivative="space")


def test_dfpc_refuses_an_unresolved_auto_derivative() -> None:
    """"auto" depends on the model folder; only the control stack may decide it, never the law."""
    with pytest.raises(ValueError, match=r"workstation\.control\.stack"):
        DFPC(ControllerConfig(kind="dfpc", dfpc_derivative="auto"))
    with pytest.raises(ValueError, match=r"workstation\.control\.stack"):
        ControlLoop(ControllerConfig(kind="dfpc"), s_hat_predictor=lambda r: SHatPrediction(np.zeros(10)))


def test_dfpc_acts_before_pd_on_a_predicted_drift() -> None:
    n, start, h, dt = 40, 20, 10, 1 / 60
    s = script(n, start, 0.004)
    cfg = dict(dfpc_kp=(0.5,), dfpc_kd=(0.0,), pd_kp=5.0, pd_kd=0.0, stem_shift_sign=1)
    pd, dfpc, ol = (PD(ControllerConfig(kind="pd", **cfg)),
                    DFPC(ControllerConfig(kind="dfpc", **cfg, **TIME)),
                    OpenLoop(ControllerConfig(kind="open-loop")))
    first: dict[str, int] = {}
    for k in range(n):
        s_hat = s[k + 1:k + 1 + h]  # a perfect forward model of the scripted drift
        for name, ctl in (("pd", pd), ("dfpc", dfpc), ("open-loop", ol)):
            out = ctl.step(ControlInput(k * dt, True, float(s[k]), 0.5, s_hat, sign=1.0))
            if abs(out.action_rad_s) > 1e-9 and name not in first:
                first[name] = k
                assert out.action_rad_s < 0  # towards the base for a tip-ward drift (g = +1)
    assert "open-loop" not in first
    assert first["dfpc"] == start + 1 - h  # acts as soon as the drift enters the horizon
    assert first["pd"] == start + 1  # reacts once the stem has moved
    assert first["dfpc"] < first["pd"]


def test_saturation_and_rate_limit() -> None:
    ctl = PD(ControllerConfig(kind="pd", pd_kp=100.0, pd_kd=0.0, max_rate_rad_s=0.5,
                              max_accel_rad_s2=6.0))
    actions = [ctl.step(ControlInput(k * 0.01, True, 0.9, 0.5, None, sign=1.0)).action_rad_s
               for k in range(30)]
    steps = np.abs(np.diff(actions))
    assert np.all(steps <= 6.0 * 0.01 + 1e-12)
    assert min(actions) == pytest.approx(-0.5) and all(a >= -0.5 - 1e-12 for a in actions)
    out = ctl.step(ControlInput(0.31, False, None, 0.5, None, sign=1.0))
    assert out.action_rad_s == 0.0 and not out.active  # out of contact: zero at once


def test_stem_shift_sign_follows_the_geometry() -> None:
    level = (0.0, 0.0, 0.0, 1.0)  # finger axis along base +X
    assert stem_shift_sign(level, +1) == -1.0  # pushing +Y with the tip leading: stem goes to the base
    assert stem_shift_sign(level, -1) == +1.0
    turned = quat_from_axis_angle((0, 0, 1), math.pi)  # finger axis along base -X
    assert stem_shift_sign(turned, +1) == +1.0


def test_config_from_toml_and_errors(tmp_path: Path) -> None:
    good = tmp_path / "c.toml"
    good.write_text('[controller]\ndfpc_kp = [0.1, 0.2]\nmax_rate_rad_s = 0.3\n'
                    '[contact]\non_score = 0.1\noff_score = 0.05\n')
    ctl, contact = load_control_config(good, kind="pd")
    assert ctl.kind == "pd" and ctl.dfpc_kp == (0.1, 0.2) and contact.on_score == 0.1
    with pytest.raises(ValueError, match="horizon"):
        ctl.gains(10)
    bad = tmp_path / "bad.toml"
    bad.write_text("[controller]\nmax_rate_rad_s = -1\n")
    with pytest.raises(ConfigError, match="max_rate_rad_s"):
        load_control_config(bad)
    bad.write_text("[contact]\non_score = 0.01\noff_score = 0.02\n")
    with pytest.raises(ConfigError, match="off_score"):
        load_control_config(bad)


# -- contact and the loop -------------------------------------------------------------

SIZE = 64


def stem_image(s: float | None, depth: float = 0.6) -> np.ndarray:
    """A membrane image: flat grey, plus a pressed band at column s * SIZE when touching."""
    img = np.full((3, SIZE, SIZE), 0.3, np.float32)
    if s is not None:
        c = round(s * (SIZE - 1))
        img[:, 20:44, max(0, c - 2):c + 3] += depth
    return np.clip(img, 0.0, 1.0)


class CentroidLocator:
    """Localises by the centroid of |frame - reference| along the image columns."""

    def locate(self, frames: np.ndarray, reference: np.ndarray) -> np.ndarray:
        diff = np.abs(frames - reference[None]).mean(axis=(1, 2))  # (N, W)
        cols = np.arange(diff.shape[1])
        return (diff * cols).sum(axis=1) / np.maximum(diff.sum(axis=1), 1e-9) / (diff.shape[1] - 1)


def test_displacement_score_and_tracker() -> None:
    ref = stem_image(None)
    assert displacement_score(ref, ref, 0.05) == 0.0
    # 24 x 5 pressed pixels of 4096: the top 2 % (82 pixels) all lie in the band
    assert displacement_score(stem_image(0.5), ref, 0.02) == pytest.approx(0.6, abs=1e-6)
    assert displacement_score(stem_image(0.5), ref, 0.05) == pytest.approx(120 * 0.6 / 205, rel=1e-4)
    tracker = ContactTracker(ContactConfig(reference_frames=2, on_frames=2, off_frames=2))
    seq = [None, None, None, 0.5, 0.5, 0.5, None, None, 0.4, 0.4]
    ups = [tracker.update(stem_image(s)) for s in seq]
    assert [u.in_contact for u in ups] == [False, False, False, False, True, True, True, False,
                                           False, True]
    assert ups[4].first_contact and ups[7].lost and ups[9].regained and not ups[9].first_contact


def test_the_score_on_the_mean_of_recent_frames_lowers_the_noise_not_the_dent() -> None:
    """``score_frames`` scores the mean of the last n frames: on the sim's own camera (fresh noise
    every frame, the models' 64 x 64 view) the no-contact score falls, a held press's does not."""
    from workstation.models.preprocess import to_model_image
    from workstation.sim.renderer import MembraneContact, TactileRenderer, membrane_radius_m

    r = TactileRenderer(seed=9)
    radius = float(membrane_radius_m(0.5))  # a stem's press half way up the contact line
    press = MembraneContact(point_F=np.array([0.030, radius, 0.0]), normal_force_n=0.15,
                            shear_F=np.zeros(3))

    def frames(contacts: tuple[MembraneContact, ...], first: int, n: int) -> list[np.ndarray]:
        return [to_model_image(r.render(contacts, frame_index=17 * k)) for k in range(first, first + n)]

    free, pressed = frames((), 0, 5 + 12), frames((press,), 40, 12)
    peaks = {}
    for n in (1, 3):
        tracker = ContactTracker(ContactConfig(reference_frames=5, score_frames=n, on_score=0.5,
                                               off_score=0.4))
        scores = [tracker.update(f).score for f in free + pressed]
        peaks[n] = (max(scores[5 + n:17]), min(scores[17 + n:]))  # (noise, dent) once n are in
    assert peaks[3][0] < 0.8 * peaks[1][0]  # the noise floor falls
    assert peaks[3][1] > 0.9 * peaks[1][1]  # the dent does not
    with pytest.raises(ValueError, match="score_frames"):
        ContactConfig(score_frames=0)


def state_at(t_ns: int, y: float, push: PushSpec | None, push_t_s: float) -> RobotState:
    return RobotState(robot_id="panda0", seq=0, stamp_wall_ns=t_ns, stamp_mono_ns=t_ns,
                      position_m=(0.4, y, 0.3), orientation_xyzw=(0.0, 0.0, 0.0, 1.0),
                      euler_zyx_rad=(0.0, 0.0, 0.0), linear_velocity_m_s=(0.0, 0.0, 0.0),
                      angular_velocity_rad_s=(0.0, 0.0, 0.0), push_id=1 if push else 0,
                      push_phase="pushing" if push else "idle", push_t_s=push_t_s, push=push,
                      yaw_rate_rad_s=0.0)


def run_loop(kind: str, s_seq: list[float | None], oracle: bool = True,
             max_age_ms: float = 100.0) -> tuple[list, list[PredictionRequest]]:
    push = PushSpec(trajectory="linear", distance_m=0.1, duration_s=2.0, direction=1)
    requests: list[PredictionRequest] = []
    period_ns = 16_666_667

    def predictor(req: PredictionRequest) -> SHatPrediction:
        requests.append(req)
        k = round(req.capture_ns / period_ns)
        future = [s_seq[min(k + i, len(s_seq) - 1)] for i in range(1, 11)]
        return SHatPrediction(np.array([32 / 63 if v is None else v for v in future]))

    loop = ControlLoop(ControllerConfig(kind=kind, dfpc_kp=(0.5,), dfpc_kd=(0.0,), pd_kd=0.0,
                                        max_frame_age_ms=max_age_ms, **TIME),
                       ContactConfig(reference_frames=3), locator=CentroidLocator(),
                       s_hat_predictor=predictor if oracle else None)
    results = []
    for k, s in enumerate(s_seq):
        t = k * period_ns
        st = state_at(t, 0.001 * k, push, k * period_ns * 1e-9)
        frame = FrameInput(seq=k, capture_ns=t, image=stem_image(s),
                           pose6=np.array([0.4, 0.001 * k, 0.3, 0.0, 0.0, 0.0]),
                           orientation_xyzw=np.array([0.0, 0.0, 0.0, 1.0]), state=st)
        results.append(loop.step(frame, now_ns=t + 2_000_000))
    return results, requests


def test_clm_frames_reads_s_t_off_the_mean_of_the_last_frames() -> None:
    """``[controller] clm_frames = 3``: s_t is the locator's reading of the mean of the last 3
    frames, not of the frame alone; more frames than the model's context are refused."""
    push = PushSpec(trajectory="linear", distance_m=0.1, duration_s=2.0, direction=1)
    period_ns = 16_666_667
    images = [stem_image(None)] * 4 + [stem_image(s) for s in (0.3, 0.5, 0.7, 0.7, 0.9)]
    loops = {n: ControlLoop(ControllerConfig(kind="pd", clm_frames=n, **TIME),
                            ContactConfig(reference_frames=3), locator=CentroidLocator()) for n in (1, 3)}
    got: dict[int, list[float | None]] = {1: [], 3: []}
    for k, image in enumerate(images):
        t = k * period_ns
        for n, loop in loops.items():
            frame = FrameInput(seq=k, capture_ns=t, image=image, pose6=np.zeros(6),
                               orientation_xyzw=np.array([0.0, 0.0, 0.0, 1.0]),
                               state=state_at(t, 0.0, push, k * period_ns * 1e-9))
            got[n].append(loop.step(frame, now_ns=t + 1_000_000).s_t)
    reference = np.mean(np.stack(images[:3]), axis=0)
    loc = CentroidLocator()
    for k in range(6, len(images)):
        alone = float(loc.locate(images[k][None], reference)[0])
        mean = float(loc.locate(np.mean(np.stack(images[k - 2:k + 1]), axis=0)[None], reference)[0])
        assert got[1][k] == pytest.approx(alone, abs=1e-6)
        assert got[3][k] == pytest.approx(mean, abs=1e-6) and abs(mean - alone) > 0.01
    with pytest.raises(ValueError, match="clm_frames"):
        ControlLoop(ControllerConfig(kind="pd", clm_frames=6), locator=CentroidLocator())
    with pytest.raises(ValueError, match="clm_frames"):
        ControllerConfig(clm_frames=0)


def test_loop_first_contact_sets_s_ref_and_reports_loss() -> None:
    s_seq: list[float | None] = [None] * 5 + [38 / 63] * 10 + [None] * 5
    results, _ = run_loop("pd", s_seq)
    events = [e for r in results for e in r.events]
    assert Event("no-contact reference captured", "INFO") in events
    first = next(r for r in results if any(e.text.startswith("contact at") for e in r.events))
    assert first.seq == 6  # on_frames = 2 consecutive frames
    assert first.s_ref == pytest.approx(0.6, abs=0.02) and first.pivot == pytest.approx(0.6, abs=0.02)
    assert Event("contact lost", "WARN") in [e for r in results[15:] for e in r.events]
    assert all(r.yaw_rate_rad_s == 0.0 for r in results if not r.in_contact)
    assert all(r.valid_for_ms == pytest.approx(50.0, rel=1e-3) for r in results)  # 3 frames at 60 Hz


def test_loop_dfpc_acts_before_pd_and_plans_the_push() -> None:
    base = 32 / 63  # exactly one image column, so the centroid locator has no rounding error
    drift: list[float | None] = [None] * 5 + [base] * 20 + [base + k / 63 for k in range(1, 16)]
    dfpc, requests = run_loop("dfpc", drift)
    pd, _ = run_loop("pd", drift)
    first_d = next(r.seq for r in dfpc if abs(r.yaw_rate_rad_s) > 1e-6)
    first_p = next(r.seq for r in pd if abs(r.yaw_rate_rad_s) > 1e-6)
    assert first_d < first_p
    assert first_d <= 25 - 10 + 1 and first_p >= 25
    # with the finger along +X pushing +Y, a tip-ward drift is met by a positive yaw (g = -1)
    assert next(r.yaw_rate_rad_s for r in dfpc if abs(r.yaw_rate_rad_s) > 1e-6) > 0
    req = requests[-1]
    assert req.frames.shape == (5, 3, 64, 64) and req.poses.shape == (15, 6)
    assert np.all(np.diff(req.poses[5:, 1]) > 0)  # planned poses advance along +Y with the push
    assert len(dfpc[-1].s_hat) == 10 and len(dfpc[-1].error) == 10


def test_a_start_up_gap_does_not_stretch_the_command_validity() -> None:
    """The first inference is slow and skips frames: one 150 ms gap in the capture stamps
    must not become the frame period (it would make every command valid for 300 ms, the
    10 Hz bound). The nominal 60 Hz holds until five spacings are known; then the median
    of the measured ones (here 30 Hz) takes over."""
    loop = ControlLoop(ControllerConfig(kind="pd"), ContactConfig(reference_frames=3),
                       locator=CentroidLocator())
    stamps = [0, 150_000_000] + [150_000_000 + k * 33_333_333 for k in range(1, 7)]
    valid = []
    for k, t in enumerate(stamps):
        frame = FrameInput(seq=k, capture_ns=t, image=stem_image(None), pose6=None)
        valid.append(loop.step(frame, now_ns=t + 1_000_000).valid_for_ms)
    assert valid[:5] == [pytest.approx(50.0, rel=1e-3)] * 5  # 3 frames at the nominal 60 Hz
    assert valid[-1] == pytest.approx(100.0, rel=1e-3)  # 3 frames at the measured 30 Hz


def test_loop_never_acts_on_a_stale_frame() -> None:
    results, _ = run_loop("pd", [None] * 5 + [0.6] * 3 + [0.8] * 5, max_age_ms=1.0)
    assert all(r.lapsed and r.valid_for_ms == 0.0 and r.yaw_rate_rad_s == 0.0 for r in results)


def test_dfpc_needs_a_predictor() -> None:
    with pytest.raises(ValueError, match="s_hat predictor"):
        run_loop("dfpc", [None] * 3, oracle=False)


def test_model_s_hat_runs_the_tfm_then_the_clm() -> None:
    import torch

    from workstation.control.stack import TFMSHat
    from workstation.models.folder import random_bundle
    from workstation.models.inference import EagerPredictor
    from workstation.models.tfm import TFMConfig

    torch.set_num_threads(1)
    tcfg = TFMConfig(enc_channels=(8, 16), dec_channels=8, output="thesis")
    bundle = random_bundle(seed=2, tfm_config=tcfg)
    predictor = EagerPredictor(bundle, threads=1)
    rng = np.random.default_rng(0)
    request = PredictionRequest(frames=rng.random((5, 3, 64, 64), dtype=np.float32),
                                poses=rng.uniform(-1, 1, (15, 6)),
                                reference=np.zeros((3, 64, 64), np.float32),
                                state=None, frame_period_s=1 / 60, capture_ns=0)

    out = TFMSHat(predictor, bundle.scaler)(request)
    assert out.s_hat.shape == (10,) and np.all((out.s_hat >= 0) & (out.s_hat <= 1))
    assert out.frames is not None and out.frames.shape == (10, 3, 64, 64)
    # the fused step agrees with rollout-then-locate
    frames = predictor.predict(request.frames, bundle.scaler.transform(request.poses))
    np.testing.assert_allclose(out.frames, frames, atol=1e-6)
    np.testing.assert_allclose(out.s_hat, predictor.locate(frames, request.reference), atol=1e-6)


def test_a_press_near_the_tip_stands_out_on_the_shipped_contact_image_and_not_on_the_models() -> None:
    """Near the tip the markers are small: at the models' 64 x 64 a light press there lifts the
    score little above the camera's noise; the shipped contact score (a finer image, the map
    smoothed) lifts it far above, over the shipped on_score, with the noise under off_score (a
    0.2 N press at s = 0.8: 2.2x the noise at 64 x 64, 9.6x on the contact image)."""
    from workstation.control.stack import folder_gains
    from workstation.geometry import FINGER_LENGTH_M
    from workstation.models import DEFAULT_MODEL_DIR
    from workstation.models.preprocess import to_model_image
    from workstation.sim.renderer import MembraneContact, TactileRenderer, membrane_radius_m

    _, shipped = load_control_config(None, base=folder_gains(DEFAULT_MODEL_DIR))
    assert shipped.image_size > 64 and shipped.blur_px > 0
    r = TactileRenderer(seed=11)
    s = 0.8  # zone 1's far end
    press = MembraneContact(point_F=np.array([s * FINGER_LENGTH_M, float(membrane_radius_m(s)), 0.0]),
                            normal_force_n=0.2, shear_F=np.zeros(3))
    bgr_free = [r.render((), frame_index=13 * k) for k in range(5 + 12)]
    bgr_pressed = [r.render((press,), frame_index=13 * k) for k in range(40, 52)]
    models64 = ContactConfig(reference_frames=5, score_frames=3, top_fraction=0.02, on_score=0.5,
                             off_score=0.4)
    contact = replace(shipped, reference_frames=5, on_score=0.5, off_score=0.4)  # scores only
    ratio, floors = {}, {}
    for name, cfg in (("models", models64), ("contact", contact)):
        tracker = ContactTracker(cfg)
        scores = [tracker.update(to_model_image(b), to_model_image(b, cfg.image_size)).score
                  for b in bgr_free + bgr_pressed]
        noise, dent = max(scores[5 + 3:17]), min(scores[17 + 3:])
        ratio[name], floors[name] = dent / noise, (noise, dent)
    assert ratio["contact"] > 2.0 * ratio["models"], (ratio, floors)
    noise, dent = floors["contact"]
    assert noise < shipped.off_score < shipped.on_score < dent, (floors, shipped)


def test_contact_image_settings_are_checked() -> None:
    with pytest.raises(ValueError, match="image_size"):
        ContactConfig(image_size=8)
    with pytest.raises(ValueError, match="blur_px"):
        ContactConfig(blur_px=-1.0)
    tracker = ContactTracker(ContactConfig(reference_frames=1, image_size=128))
    tracker.update(np.zeros((3, 64, 64), np.float32), np.zeros((3, 128, 128), np.float32))
    assert tracker.reference is not None and tracker.reference.shape == (3, 64, 64)
    assert tracker.score_reference is not None and tracker.score_reference.shape == (3, 128, 128)
    with pytest.raises(ValueError, match="score image"):
        tracker.update(np.zeros((3, 64, 64), np.float32), np.zeros((3, 64, 64), np.float32))
