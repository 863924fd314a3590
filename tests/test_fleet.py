"""A fleet over real Zenoh on loopback: 3 finger agents and 2 kinematic bridges as real processes,
one ``tfm-workstation run --fingers ... --robots ...`` controller; every finger's commands reach its
own robot only, and killing one finger (by pid) leaves the others' command rate as it was."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from protocol import keys
from protocol.messages import TactileFrame, YawCommand
from protocol.settings import ConfigError
from protocol.transport import Subscription, ZenohSettings, open_session
from tests.waiting import wait_until
from workstation.commands.status import look
from workstation.demo.processes import ProcessSet, python_command
from workstation.fleet import FleetMap, load_fleet_table, parse_fleet, resolve_fleet

FLEET = (("finger0", "panda0"), ("finger1", "panda1"), ("finger2", "panda1"))
WINDOW_S = 6.0  # each rate window; bounded, and long enough for ~180 frames a finger
FPS = 30  # each synthetic finger's rate: 3 fingers, 2 bridges and the controller share 2 cores
STARTUP_S = 240.0  # torch import and graph compile on a loaded 2-core machine


def test_parse_fleet_pairs_and_refuses_what_is_ambiguous(tmp_path: Path) -> None:
    assert parse_fleet("finger0,finger1,finger2", "panda0,panda1,panda1").pairs == FLEET
    assert parse_fleet("a,b", "r").pairs == (("a", "r"), ("b", "r"))
    assert parse_fleet("a", None).pairs == (("a", keys.DEFAULT_ROBOT_ID),)
    with pytest.raises(ValueError, match="one robot per finger"):
        parse_fleet("a,b,c", "x,y")
    with pytest.raises(ValueError, match="given twice"):
        parse_fleet("a,a", "x")
    with pytest.raises(ValueError, match="id must be"):
        parse_fleet("a,b*", "x")
    fleet = FleetMap(FLEET)
    assert fleet.robots == ("panda0", "panda1") and fleet.fingers_of("panda1") == ("finger1", "finger2")
    toml = tmp_path / "lab.toml"
    toml.write_text('[fleet]\nfinger0 = "panda0"\nfinger1 = "panda1"\nfinger2 = "panda1"\n')
    assert load_fleet_table(toml) == fleet
    assert resolve_fleet(None, None, "finger0", "panda0", toml) == fleet
    assert resolve_fleet("x", "y", "finger0", "panda0", toml).pairs == (("x", "y"),)  # flags win
    assert resolve_fleet(None, None, "f", "r", None).pairs == (("f", "r"),)
    toml.write_text('[fleet]\nfinger0 = 3\n')
    with pytest.raises(ConfigError, match=r"\[fleet\] finger0: expected the robot id"):
        load_fleet_table(toml)
    with pytest.raises(ConfigError, match="--robots needs --fingers"):
        resolve_fleet(None, "panda0", "finger0", "panda0", None)


def _start(procs: ProcessSet, logs: Path, name: str, *argv: str) -> None:
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    procs.start(name, python_command(*argv), logs / f"{name}.log", env)


class Heard:
    """Frames (capture stamp -> finger) and commands (robot, stamp, finger) with arrival times."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.stamps: dict[int, str] = {}
        self.frames: list[tuple[float, str]] = []
        self.commands: list[tuple[float, str, int]] = []  # (arrival, robot, frame_capture_wall_ns)

    def frame(self, m: TactileFrame) -> None:
        with self.lock:
            self.stamps[m.capture_wall_ns] = m.finger_id
            self.frames.append((time.monotonic(), m.finger_id))

    def command(self, m: YawCommand) -> None:
        with self.lock:
            self.commands.append((time.monotonic(), m.robot_id, m.frame_capture_wall_ns))

    def attributed(self, since: float = 0.0, until: float = float("inf")) -> list[tuple[str, str]]:
        """(robot, finger) of every command answering a frame this test heard."""
        with self.lock:
            return [(robot, self.stamps[st]) for t, robot, st in self.commands
                    if since <= t < until and st in self.stamps]

    def rates(self, since: float, until: float) -> dict[str, tuple[int, int]]:
        """finger -> (commands, frames) in [since, until)."""
        cmds = self.attributed(since, until)
        with self.lock:
            frames = [f for t, f in self.frames if since <= t < until]
        return {f: (sum(1 for _, g in cmds if g == f), frames.count(f)) for f, _ in FLEET}


@pytest.fixture
def lab(tmp_path: Path, zenoh_port: int) -> Iterator[tuple[ProcessSet, object, Heard, str]]:
    ep = f"tcp/127.0.0.1:{zenoh_port}"
    conn = ("--listen", "tcp/127.0.0.1:0", "--connect", ep)
    children = ProcessSet()
    heard = Heard()
    # The rendezvous is a router, as a lab's workstation runs one (tfm-workstation router): a
    # late peer (status, below) sees every token through it at once, not only once gossip has
    # connected it to each finger directly (which a loaded machine can take longer than its look).
    with open_session(ZenohSettings(mode="router", listen=(ep,), connect=())) as session:
        subs = [Subscription(session, "tfm/finger/*/frame", heard.frame, TactileFrame),
                Subscription(session, "tfm/robot/*/cmd", heard.command, YawCommand)]
        try:
            for robot in ("panda0", "panda1"):
                _start(children, tmp_path, robot, "workstation.cli", "bridge", "--backend", "kinematic",
                       "--robot-id", robot, *conn)
            for seed, (finger, _) in enumerate(FLEET):
                _start(children, tmp_path, finger, "finger_edge.cli", "run", "--source", "synthetic",
                       "--finger-id", finger, "--fps", str(FPS), "--width", "160", "--height", "120",
                       "--seed", str(seed), *conn)
            _start(children, tmp_path, "run", "workstation.cli", "run", "--controller", "open-loop",
                   "--fingers", ",".join(f for f, _ in FLEET),
                   "--robots", ",".join(r for _, r in FLEET), "--duration-s", "400", *conn)
            yield children, session, heard, ep
        finally:
            codes = {k.split(" (pid ")[0]: v for k, v in children.stop_all(20.0).items()}
            for s in subs:
                s.close()
    assert codes["run"] == 0, (tmp_path / "run.log").read_text()[-3000:]
    assert codes["panda0"] == 0 and codes["panda1"] == 0


def _steady(children: ProcessSet, heard: Heard) -> bool:
    children.check_alive()
    now = time.monotonic()
    counts = heard.rates(now - 1.0, now)
    return all(c >= 10 for c, _ in counts.values())


def test_three_fingers_two_robots_each_to_its_own_and_a_dead_finger_delays_nobody(
        lab: tuple[ProcessSet, object, Heard, str]) -> None:
    children, session, heard, ep = lab
    wait_until(lambda: _steady(children, heard), STARTUP_S, "commands for every finger", poll_s=0.1)

    # Discovery: every finger, robot and controller loop holds its liveliness token.
    view = look(session, 3.0)
    assert view.fingers == ("finger0", "finger1", "finger2")
    assert view.robots == ("panda0", "panda1")
    assert view.controllers == ("finger0", "finger1", "finger2")

    before_start = time.monotonic()
    wait_until(lambda: time.monotonic() >= before_start + WINDOW_S, WINDOW_S + 5, "window A")
    before = heard.rates(before_start, before_start + WINDOW_S)

    victim = next(p for p in children.children if p.name == "finger2")
    assert victim.proc is not None
    victim.proc.send_signal(signal.SIGKILL)  # a finger that dies: no goodbye, its token lapses
    victim.proc.wait(timeout=10)
    children.stop(victim)  # reaped and out of the set: the rest must keep running
    wait_until(lambda: "finger2" not in look(session, 1.0).fingers, 15, "finger2's token to go")
    after_start = time.monotonic()
    wait_until(lambda: time.monotonic() >= after_start + WINDOW_S, WINDOW_S + 5, "window B")
    children.check_alive()
    after = heard.rates(after_start, after_start + WINDOW_S)

    # Every command that answers a frame went to that finger's robot and no other.
    pairs = heard.attributed()
    robot_of = dict(FLEET)
    wrong = [(r, f) for r, f in pairs if robot_of[f] != r]
    assert not wrong, f"{len(wrong)} commands went to another finger's robot: {wrong[:5]}"
    assert {f for _, f in pairs} == {"finger0", "finger1", "finger2"}

    # The survivors' command rate in window B: at least 90 % of what it was in window A, or of what
    # its frames in window B allow at window A's answer rate, whichever is fewer. Other work on the
    # machine moves the synthetic cameras' rate both ways: fewer frames cannot be answered, and more
    # frames (finger2's CPU freed) can outrun a controller that was already using all it had. A loop
    # held up by the dead finger falls below both.
    for finger in ("finger0", "finger1"):
        (ca, fa), (cb, fb) = before[finger], after[finger]
        assert fa > 0 and fb > 0 and ca > 0
        allowed = min(ca, fb * ca / fa)
        print(f"{finger}: {ca / WINDOW_S:.1f} -> {cb / WINDOW_S:.1f} commands/s, frames {fa} -> {fb}, "
              f"{cb / allowed:.3f} of what window B allowed")
        assert cb >= 0.9 * allowed, f"{finger}: {before[finger]} -> {after[finger]} (commands, frames)"
    # The dead finger's loop answers at most the frames in flight when it died, then nothing.
    assert after["finger2"][0] <= 3, after["finger2"]

    out = subprocess.run([sys.executable, "-m", "workstation.cli", "status", "--json", "--timeout-s", "3",
                          "--listen", "tcp/127.0.0.1:0", "--connect", ep],
                         capture_output=True, text=True, timeout=60,
                         env=dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1])))
    assert out.returncode == 0, out.stderr
    listed = json.loads(out.stdout)
    assert listed["fingers"] == ["finger0", "finger1"] and listed["robots"] == ["panda0", "panda1"]
    assert listed["controllers"] == ["finger0", "finger1", "finger2"]  # its loop still runs, idle


class SlowLocator:
    """A predictor whose every call costs ``cost_s`` of compute (a slow CPU), for the start-up check."""

    backend, precision = "eager", "f32"

    def __init__(self, cost_s: float) -> None:
        self.cost_s = cost_s
        self.calls = 0

    def locate(self, frames: object, reference: object) -> list[float]:
        self.calls += 1
        time.sleep(self.cost_s)  # stands for compute time, not a wait for an event
        return [0.5]


def test_start_up_measures_the_step_and_warns_when_the_fleet_cannot_keep_up(
        caplog: pytest.LogCaptureFixture) -> None:
    from workstation.control.config import ControllerConfig
    from workstation.control.stack import ControlStack, Models
    from workstation.live.fleet import STARTUP_STEPS, check_step_time

    slow = SlowLocator(0.006)  # at least 6 ms a frame: one finger fits in 16.7 ms, three do not
    models = Models(predictor=slow, scaler=None, has_drift=False, context=5, horizon=10)  # type: ignore[arg-type]
    stack = ControlStack(ControllerConfig(kind="pd"), None, models, None)  # type: ignore[arg-type]
    with caplog.at_level("INFO", logger="workstation.live.fleet"):
        ms = check_step_time(stack, fingers=3)
    assert ms is not None and ms >= 6.0
    assert 1 <= slow.calls <= STARTUP_STEPS  # bounded: never more than 12 calls (or 0.5 s of them)
    assert "cannot keep up with the frame rate" in caplog.text and "x 3 finger(s)" in caplog.text
    assert check_step_time(ControlStack(ControllerConfig(kind="open-loop"), None, None, None)) is None  # type: ignore[arg-type]
