"""``tfm-workstation run`` against in-process fakes of the finger and the bridge over real Zenoh.

The fakes publish real protocol messages on real sessions on a free loopback
port: a finger (JPEG TactileFrames at 60 Hz, a clock queryable whose clock runs
200 ms behind) and a bridge (RobotState at 1 kHz with a push in progress, every
YawCommand collected). The controller runs as the real command, in-process
(``--duration-s``) or as a subprocess ended by SIGTERM; its Rerun file is read
back.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import zenoh
from rerun.chunk import RrdReader

from protocol import keys
from protocol.clock import wall_ns
from protocol.images import encode_jpeg
from protocol.messages import (
    ClockProbe,
    ClockReply,
    ControlTelemetry,
    PushSpec,
    RobotState,
    TactileFrame,
    YawCommand,
)
from protocol.transport import MessagePublisher, QueryServer, Subscription, loopback_settings, open_session
from tests.waiting import wait_until

FINGER_CLOCK_OFFSET_NS = -200_000_000  # the finger's clock runs 200 ms behind the workstation's
W, H = 160, 120


def membrane(s: float | None) -> np.ndarray:
    """A grey membrane with a dot grid; a pressed dark band at column s when touching (BGR)."""
    img = np.full((H, W, 3), 90, np.uint8)
    img[::8, ::8] = 230
    if s is not None:
        c = 20 + round(s * (H - 1))  # within the centre square the models see
        img[30:90, max(0, c - 3):c + 4] = 20
    return img


@dataclass
class FakeFinger:
    """Frames of a stem that touches after ``contact_after_s`` and then drifts towards the tip."""

    session: zenoh.Session
    fps: float = 60.0
    contact_after_s: float = 0.5
    published: int = 0
    _stop: threading.Event = field(default_factory=threading.Event)

    def run(self) -> None:
        pub = MessagePublisher(self.session, keys.finger_frame("finger0"), live=True)
        clock = QueryServer(self.session, keys.finger_clock("finger0"), self._clock, expect=ClockProbe)
        t0 = time.monotonic()
        t0_wall = wall_ns()
        period = 1.0 / self.fps
        try:
            seq = 0
            while not self._stop.is_set():
                t = seq * period  # exposure times are regular, however late a frame goes out
                s = None if t < self.contact_after_s else min(0.9, 0.4 + 0.1 * (t - self.contact_after_s))
                capture = t0_wall + round(t * 1e9) + FINGER_CLOCK_OFFSET_NS
                data = encode_jpeg(membrane(s), 90)
                pub.put(TactileFrame(finger_id="finger0", seq=seq, capture_mono_ns=time.monotonic_ns(),
                                     capture_wall_ns=capture, publish_wall_ns=capture, encoding="jpeg",
                                     width=W, height=H, data=data))
                self.published += 1
                seq += 1
                self._stop.wait(max(0.0, t0 + seq * period - time.monotonic()))
        finally:
            clock.close()
            pub.close()

    def _clock(self, probe: ClockProbe | None) -> ClockReply:
        assert probe is not None
        t2 = wall_ns() + FINGER_CLOCK_OFFSET_NS
        return ClockReply("finger0", probe.t1_wall_ns, t2, wall_ns() + FINGER_CLOCK_OFFSET_NS)


@dataclass
class FakeBridge:
    """RobotState at 1 kHz along a linear push; collects the controller's commands."""

    session: zenoh.Session
    rate_hz: float = 1000.0
    commands: list[YawCommand] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)

    def run(self) -> None:
        spec = PushSpec(trajectory="linear", distance_m=0.2, duration_s=20.0, direction=1)
        pub = MessagePublisher(self.session, keys.robot_state("panda0"), control=True)
        sub = Subscription(self.session, keys.robot_cmd("panda0"), self.commands.append, expect=YawCommand)
        t0 = time.monotonic()
        try:
            seq = 0
            while not self._stop.is_set():
                t = time.monotonic() - t0
                now = wall_ns()
                pub.put(RobotState(
                    robot_id="panda0", seq=seq, stamp_wall_ns=now, stamp_mono_ns=time.monotonic_ns(),
                    position_m=(0.4, 0.01 * t, 0.3), orientation_xyzw=(0.0, 0.0, 0.0, 1.0),
                    euler_zyx_rad=(0.0, 0.0, 0.0), linear_velocity_m_s=(0.0, 0.01, 0.0),
                    angular_velocity_rad_s=(0.0, 0.0, 0.0), push_id=1, push_phase="pushing",
                    push_t_s=t, push=spec, yaw_rate_rad_s=0.0))
                seq += 1
                self._stop.wait(max(0.0, t0 + seq / self.rate_hz - time.monotonic()))
        finally:
            sub.close()
            pub.close()


@dataclass
class Fakes:
    port: int
    finger: FakeFinger
    bridge: FakeBridge
    telemetry: list[ControlTelemetry]


@pytest.fixture
def fakes(zenoh_port: int) -> Iterator[Fakes]:
    settings = loopback_settings(zenoh_port)
    with open_session(settings) as s_bridge, open_session(settings) as s_finger:
        finger, bridge = FakeFinger(s_finger), FakeBridge(s_bridge)
        telemetry: list[ControlTelemetry] = []
        sub = Subscription(s_bridge, keys.ctrl_telemetry("finger0"), telemetry.append,
                           expect=ControlTelemetry)
        threads = [threading.Thread(target=x.run, daemon=True) for x in (bridge, finger)]
        for t in threads:
            t.start()
        try:
            yield Fakes(zenoh_port, finger, bridge, telemetry)
        finally:
            finger._stop.set()
            bridge._stop.set()
            for t in threads:
                t.join(timeout=5)
            sub.close()


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import torch

    from workstation.models.folder import random_bundle, save_model_folder
    from workstation.models.tfm import TFMConfig

    torch.set_num_threads(1)
    # Narrow layers keep a step at a few ms on a shared 2-core CI box; the shapes are the thesis's.
    tcfg = TFMConfig(enc_channels=(8, 16), dec_channels=8, output="thesis")
    bundle = random_bundle(seed=3, tfm_config=tcfg)
    return save_model_folder(tmp_path_factory.mktemp("model") / "m", tfm=bundle.tfm, clm=bundle.clm,
                             scaler=bundle.scaler)


def connection(port: int) -> list[str]:
    return ["--connect", f"tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0"]


def read_rrd(path: Path) -> dict[str, list[dict[str, list]]]:
    """entity path -> its chunks' columns (component and timeline columns as Python lists)."""
    out: dict[str, list[dict[str, list]]] = {}
    for chunk in RrdReader(path).store().stream():
        rb = chunk.to_record_batch()
        cols = {}
        for name in rb.schema.names:
            col = rb.column(name)
            cols[name] = col.cast("int64").to_pylist() if pa.types.is_timestamp(col.type) \
                else col.to_pylist()
        out.setdefault(chunk.entity_path, []).append(cols)
    return out


def column(chunks: list[dict[str, list]], suffix: str) -> list:
    values: list = []
    for cols in chunks:
        name = next((n for n in cols if n.endswith(suffix)), None)
        if name is not None:
            values.extend(cols[name])
    return values


def test_run_dfpc_in_process_writes_a_readable_recording(fakes: Fakes, model_dir: Path,
                                                         tmp_path: Path) -> None:
    from workstation.cli import main

    rrd = tmp_path / "run.rrd"
    wait_until(lambda: fakes.finger.published > 3, 10, "the fake finger to publish")
    # 8 s: the eager step of this narrow model takes 140-340 ms on an AVX2/AVX-512 CPU without
    # bf16, so 4 s gave 14-19 commands there.
    rc = main(["run", "--controller", "dfpc", "--model", str(model_dir), "--backend", "eager",
               "--threads", "1", "--rerun", f"save:{rrd}", "--duration-s", "8",
               *connection(fakes.port)])
    assert rc == 0
    cmds = list(fakes.bridge.commands)
    tele = list(fakes.telemetry)
    assert len(cmds) >= 20 and len(tele) >= 20
    # every command answers a frame the finger published, stamped with that frame's capture time
    answered = [c for c in cmds if c.frame_seq > 0]
    assert all(c.frame_capture_wall_ns > 0 for c in answered)
    assert cmds[-1].yaw_rate_rad_s == 0.0 and cmds[-1].valid_for_ms == 0.0  # the shutdown command
    # the finger's clock (200 ms behind) is mapped: fresh frames, acted on, within the limits
    # (unmapped, every frame would look 200 ms old and none would be acted on)
    # The age is judged when the step starts (the wait for the step and the transit, not the
    # step's own compute): unmapped, it would hold the 200 ms offset.
    # Unmapped, every age would be at least the 200 ms offset; mapped, the median is the wait for
    # the step plus transit (tens of ms idle, 150+ ms measured on a loaded 2-core machine).
    late = tele[len(tele) // 2:]
    assert float(np.median([t.frame_age_ms for t in late])) < 190
    contact = [t for t in tele if t.in_contact]
    assert contact, "the controller never saw the stem"
    assert all(t.controller == "dfpc" for t in tele)
    # a frame whose pose sync could not settle (states late under load) has no prediction
    predicted = [t for t in contact if t.s_hat]
    # (eager d-FPC's TFM step takes 150+ ms on 2 cores: many in-contact frames are skipped or
    # unsynced while it runs; a quarter predicted is still every step that could be)
    assert len(predicted) >= len(contact) // 4
    assert all(len(t.s_hat) == 10 and len(t.error) == 10 for t in predicted)
    assert all(t.s_ref is not None and t.s_t is not None for t in contact)
    assert any(abs(t.action_rad_s) > 0 for t in contact)
    assert all(abs(c.yaw_rate_rad_s) <= 0.6 + 1e-9 for c in cmds)
    acted = [c for c in cmds if c.valid_for_ms > 0]
    assert acted and all(30 < c.valid_for_ms < 80 for c in acted)  # 3 frames at ~60 Hz

    rec = read_rrd(rrd)
    for entity in ("/finger0/image", "/finger0/model",
                   "/finger0/s/t", "/finger0/s/ref", "/finger0/s/pred/k10",
                   "/ctrl/error", "/ctrl/yaw/command", "/latency/compute_ms", "/latency/frame_age_ms",
                   "/world/robot/ee", "/world/robot/ee/finger", "/events", "/latency/clock_error_ms"):
        assert entity in rec, f"{entity} missing from the recording; have {sorted(rec)}"
    # Predictions beside the frames they predicted: logged when a frame arrives within the horizon
    # of a step that predicted (a CPU whose step outlasts 10 frame periods never gets there).
    made = {t.frame_seq for t in predicted}
    processed = {t.frame_seq for t in tele if t.frame_seq > 0}
    if any(0 < b - a <= 10 for a in made for b in processed):
        assert any(e.startswith("/finger0/check/k") for e in rec)
    texts = [text for row in column(rec["/events"], "TextLog:text") for text in row]
    assert any(str(t).startswith("contact at s=") for t in texts)
    yaw = [v[0] for v in column(rec["/ctrl/yaw/command"], "Scalars:scalars")]
    steps = [c for c in cmds if c.frame_seq > 0]  # each step's command, logged as it went out
    assert len(yaw) >= min(20, len(steps) - 1) and any(abs(v) > 0 for v in yaw)
    frames = column(rec["/finger0/s/t"], "frame")
    assert frames == sorted(frames) and len(frames) >= 10
    s_logged = [v[0] for v in column(rec["/finger0/s/t"], "Scalars:scalars")]
    assert all(0.0 <= v <= 1.0 for v in s_logged if not math.isnan(v))  # NaN: out of contact
    captures = column(rec["/finger0/image"], "capture")
    assert all(abs(c - time.time_ns()) < 120e9 for c in captures)  # on the workstation's wall clock
    assert any(math.isfinite(v[0]) for v in column(rec["/latency/compute_ms"], "Scalars:scalars"))


def test_run_ends_cleanly_on_sigterm(fakes: Fakes, tmp_path: Path) -> None:
    rrd = tmp_path / "ol.rrd"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "workstation.cli", "run", "--controller", "open-loop",
         "--model", str(tmp_path / "no-model"), "--sync", "approximate", "--rerun", f"save:{rrd}",
         *connection(fakes.port)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, cwd=Path(__file__).parent.parent)
    try:
        wait_until(lambda: len(fakes.telemetry) >= 10 or proc.poll() is not None, 60,
                   "telemetry from the controller")
        assert proc.poll() is None, proc.communicate()[0].decode()
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out.decode()
    wait_until(lambda: fakes.bridge.commands[-1].frame_seq == 0, 5, "the shutdown command")
    last = fakes.bridge.commands[-1]
    assert last.yaw_rate_rad_s == 0.0 and last.valid_for_ms == 0.0
    assert all(c.yaw_rate_rad_s == 0.0 for c in fakes.bridge.commands)  # open loop
    assert all(t.controller == "open-loop" and t.s_t is None for t in fakes.telemetry)
    rec = read_rrd(rrd)  # flushed and closed: readable to the end
    assert "/finger0/image" in rec and "/ctrl/yaw/command" in rec


def test_run_pfc_plans_on_the_folder_s_turn_model_and_refuses_a_folder_without_one(
        fakes: Fakes, model_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`run --controller pfc` needs the folder's turn.json; with one (a turn that moves the stem
    towards the tip, growing over 36 frames) it acts on the stem in contact."""
    import shutil

    from workstation.cli import main
    from workstation.control.pfc import FEATURES, TurnModel
    from workstation.models.folder import save_model_folder

    assert main(["run", "--controller", "pfc", "--model", str(model_dir), "--backend", "eager",
                 "--duration-s", "1", *connection(fakes.port)]) == 2
    assert "needs a model folder with a turn model" in capsys.readouterr().err
    folder = tmp_path / "with-turn"
    shutil.copytree(model_dir, folder)
    n = len(FEATURES)
    weights = np.zeros((36, 2 * n))
    weights[:, 0] = np.linspace(0.0, 0.02, 36)  # a drift towards the tip
    weights[:, n] = np.linspace(0.001, 0.04, 36)  # and the turn's gain
    save_model_folder(folder, turn_json=TurnModel(weights, np.eye(n)[0], False).to_json())
    wait_until(lambda: fakes.finger.published > 3, 10, "the fake finger to publish")
    assert main(["run", "--controller", "pfc", "--model", str(folder), "--backend", "eager",
                 "--threads", "1", "--duration-s", "4", *connection(fakes.port)]) == 0
    tele = list(fakes.telemetry)
    contact = [t for t in tele if t.in_contact and t.s_t is not None]
    assert contact and all(t.controller == "pfc" for t in tele)
    # the drift and the turn both push the stem tipwards: the plan turns against it
    assert any(abs(c.yaw_rate_rad_s) > 1e-3 for c in fakes.bridge.commands)
