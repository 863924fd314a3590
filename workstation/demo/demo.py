"""The demo: the whole system on the embedded default, as separate processes over Zenoh.

    sim bridge (realtime clock)  --SimCameraFrame-->  finger-edge run --source sim
          ^      |  RobotState                             | TactileFrame
          |      v                                         v
          '--YawCommand--  tfm-workstation run --controller open-loop|pd|dfpc

The demo process itself holds the Zenoh rendezvous port on loopback (7447 unless
told otherwise), starts the children connected to it, asks the bridge for pushes
on its ``push`` queryable, and listens to the ground truth (SimCameraFrame), the
robot state and the controller's telemetry to score every push with the same
metrics as ``experiment``. For each controller it starts a ``run`` process; for
each zone a fresh bridge (push k of a bridge is scene ``seed + k - 1``, so every
controller meets the same stems). ``finger-edge`` runs throughout. Every child is
ended by its pid with SIGTERM and must exit 0.

With ``fingers`` N > 1 it is a fleet: fingers ``finger0..`` each on its own robot
``panda0..``, one sim bridge and one ``finger-edge`` process per pair (each bridge its own
MuJoCo world with the same scene), one ``run --fingers ... --robots ...`` controller for all
of them, every robot pushed at once, and one table per finger.
"""

from __future__ import annotations

import logging
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocol import keys
from protocol.messages import (
    ControlTelemetry,
    PushReply,
    PushRequest,
    PushSpec,
    RobotState,
    SimCameraFrame,
    TactileFrame,
)
from protocol.transport import Subscription, ZenohSettings, alive_keys, open_session, query
from workstation.demo.processes import ChildFailed, ProcessSet, python_command, wait_for
from workstation.experiment.metrics import trial_metrics
from workstation.experiment.results import TrialResult, TrialSpec, experiment_json, write_json
from workstation.experiment.tables import render_tables

log = logging.getLogger(__name__)

DEMO_PORT = 7447


@dataclass(frozen=True)
class DemoConfig:
    """What the demo runs; every field has a flag in ``tfm-workstation demo``."""

    port: int = DEMO_PORT  # Zenoh rendezvous on tcp/127.0.0.1:<port>, held by the demo
    controllers: tuple[str, ...] = ("open-loop", "pd", "dfpc")
    zones: tuple[int, ...] = (1, 2)  # the thesis's Trial-1 (tip side) and Trial-2 (base side)
    pushes: int = 1  # pushes per controller and zone
    fingers: int = 1  # N finger-robot pairs (finger0/panda0 ...), one controller for all
    scene: str = "single"
    seed: int = 7  # scene of push 1 of every bridge (push k: seed + k - 1)
    direction: int = 1
    distance_m: float = 0.05  # the linear push (the scene's suggested reference)
    duration_s: float = 2.0
    model: Path | None = None  # model folder for run (None: the shipped default)
    backend: str = "auto"  # run's inference path: auto | eager | openvino | onnxruntime
    controller_config: Path | None = None  # run --config: laid over the model folder's gains
    out_dir: Path = Path(".")
    rerun: tuple[str, ...] = ()  # extra live sinks for demo.rrd: "spawn", "serve[:PORT]"
    run_rrd: bool = True  # each run process also saves its own recording (run-<controller>.rrd)
    startup_timeout_s: float = 90.0  # a child (torch import, model compile) must be up by then
    push_timeout_s: float = 30.0
    total_timeout_s: float = 280.0  # the whole demo ends by itself well within five minutes
    stop_grace_s: float = 15.0

    def __post_init__(self) -> None:
        if not 0 < self.port < 65536:
            raise ValueError(f"port must be in 1..65535, got {self.port}")
        if not self.controllers or any(c not in ("open-loop", "pd", "dfpc") for c in self.controllers):
            raise ValueError(f"controllers must be a subset of open-loop, pd, dfpc, got {self.controllers}")
        if not self.zones or any(z not in (1, 2, 3) for z in self.zones):
            raise ValueError(f"zones must be a subset of 1, 2, 3, got {self.zones}")
        if not 1 <= self.pushes <= 20:
            raise ValueError(f"pushes must be in 1..20, got {self.pushes}")
        if not 1 <= self.fingers <= 16:
            raise ValueError(f"fingers must be in 1..16, got {self.fingers}")
        if self.direction not in (-1, 1):
            raise ValueError("direction must be +1 or -1")
        for name in ("startup_timeout_s", "push_timeout_s", "total_timeout_s", "stop_grace_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")


@dataclass
class PushRecord:
    """Everything heard about one push."""

    controller: str
    zone: int
    index: int  # 1-based within this bridge
    finger: str = ""  # a fleet's finger ("" in the one-finger demo)
    push_id: int = 0
    start_wall_ns: int = 0
    frames: list[tuple[int, float | None]] = field(default_factory=list)  # (stamp_wall_ns, true s)
    actions: dict[int, float] = field(default_factory=dict)  # capture_wall_ns -> A_t
    s_est: dict[int, float | None] = field(default_factory=dict)
    compute_ms: list[float] = field(default_factory=list)
    contact_steps: int = 0  # telemetry in the push that said "in contact"
    skipped: tuple[int, int] | None = None  # the controller's skipped-frames count: first, last seen
    done: bool = False

    def doubts(self) -> list[str]:
        """Why this push's figures may not be the controller's (issue 20: load changed results)."""
        out = []
        if self.controller in ("pd", "dfpc") and self.compute_ms and not self.contact_steps:
            out.append("the controller never detected contact (its contact score stayed under "
                       "[contact] on_score: the machine's load, or a contact too faint for the score)")
        if self.skipped is not None and self.compute_ms:
            skipped = self.skipped[1] - self.skipped[0]
            if skipped > 0.25 * (skipped + len(self.compute_ms)):
                out.append(f"the controller fell behind ({skipped} frames skipped)")
        return out


class Listener:
    """Subscriptions the demo scores pushes from; callbacks run on Zenoh threads."""

    def __init__(self, session: Any, finger_id: str, robot_id: str, viz: DemoViz | None) -> None:
        self._lock = threading.Lock()
        self.current: PushRecord | None = None
        self.phase = ""
        self.push_id = 0
        self.telemetry = 0
        self.telemetry_controller = ""
        self.viz = viz
        self._subs = [
            Subscription(session, keys.sim_camera(finger_id), self._on_truth, SimCameraFrame),
            Subscription(session, keys.robot_state(robot_id), self._on_state, RobotState),
            Subscription(session, keys.ctrl_telemetry(finger_id), self._on_telemetry, ControlTelemetry),
            Subscription(session, keys.finger_frame(finger_id), self._on_frame, TactileFrame),
        ]

    def _on_truth(self, m: SimCameraFrame) -> None:
        with self._lock:
            rec = self.current
            if rec is None or rec.push_id == 0 or m.push_id != rec.push_id or rec.done:
                return
            if self.phase != "pushing" or m.stamp_wall_ns < rec.start_wall_ns:
                return
            s = m.contact_s if m.in_contact else None
            rec.frames.append((m.stamp_wall_ns, s))
        if self.viz is not None:
            self.viz.truth(rec, m.stamp_wall_ns, s)

    def _on_state(self, m: RobotState) -> None:
        with self._lock:
            self.phase, self.push_id = m.push_phase, m.push_id
            rec = self.current
            if rec is not None and rec.push_id and m.push_id == rec.push_id and m.push_phase == "done":
                rec.done = True

    def _on_telemetry(self, m: ControlTelemetry) -> None:
        if not m.frame_seq and not m.capture_wall_ns:
            return  # the controller saying why it is not acting: no decision on a frame
        with self._lock:
            self.telemetry += 1
            self.telemetry_controller = m.controller
            rec = self.current
            if rec is not None and rec.push_id:
                rec.actions[m.capture_wall_ns] = m.action_rad_s
                rec.s_est[m.capture_wall_ns] = m.s_t
                if m.capture_wall_ns >= rec.start_wall_ns:
                    rec.compute_ms.append(m.compute_ms)
                    rec.contact_steps += int(m.in_contact)
                    first = rec.skipped[0] if rec.skipped else m.skipped_frames
                    rec.skipped = (first, m.skipped_frames)
        if self.viz is not None and rec is not None:
            self.viz.telemetry(rec, m)

    def _on_frame(self, m: TactileFrame) -> None:
        if self.viz is not None:
            self.viz.frame(m, self.current)

    def begin(self, rec: PushRecord) -> None:
        with self._lock:
            self.current = rec

    def telemetry_count(self) -> int:
        with self._lock:
            return self.telemetry

    def close(self) -> None:
        for s in self._subs:
            s.close()


class DemoViz:
    """demo.rrd: ground truth and controller output per push, the tactile image, the tables."""

    def __init__(self, path: Path, extra: tuple[str, ...]) -> None:
        import rerun as rr

        from workstation.viz.layouts import DemoLayout
        from workstation.viz.stream import Recording, RerunSpec, parse_specs

        self.rr = rr
        # Never blocks the demo: a viewer that fails to start or stalls is dropped (issue 20).
        self.rec = Recording("tfm-demo", [RerunSpec("save", path=path), *parse_specs(extra)])
        self.serve_url = self.rec.serve_url or ""
        self.layout = DemoLayout(self.rec)
        self._lock = threading.Lock()
        self._frames = 0

    def _base(self, rec: PushRecord) -> str:
        where = f"{rec.finger}/" if rec.finger else ""
        base = f"pushes/{where}z{rec.zone}/p{rec.index}/{rec.controller}"
        self.layout.seen(base, rec.zone, rec.controller, rec.index)
        return base

    def _at(self, rec: PushRecord, stamp_ns: int) -> None:
        self.rec.set_time("push_time", duration=max(0.0, (stamp_ns - rec.start_wall_ns) / 1e9))
        self.rec.set_time("wall", timestamp=np.datetime64(int(stamp_ns), "ns"))

    def truth(self, rec: PushRecord, stamp_ns: int, s: float | None) -> None:
        with self._lock:
            self._at(rec, stamp_ns)
            self.rec.log(f"{self._base(rec)}/s_true", self.rr.Scalars([math.nan if s is None else s]))

    def telemetry(self, rec: PushRecord, m: ControlTelemetry) -> None:
        if not rec.push_id or m.capture_wall_ns < rec.start_wall_ns or rec.done:
            return
        with self._lock:
            self._at(rec, m.capture_wall_ns)
            base = self._base(rec)
            self.rec.log(f"{base}/s_t", self.rr.Scalars([math.nan if m.s_t is None else m.s_t]))
            self.rec.log(f"{base}/action_rad_s", self.rr.Scalars([m.action_rad_s]))
            self.rec.log(f"{base}/compute_ms", self.rr.Scalars([m.compute_ms]))

    def frame(self, m: TactileFrame, rec: PushRecord | None = None) -> None:
        with self._lock:
            self._frames += 1
            if self._frames % 2:  # 30 Hz of video is plenty for the overview and halves the file
                return
            if rec is not None and rec.push_id and not rec.done:
                self._at(rec, m.capture_wall_ns)  # on push time too, beside that push's plots
            else:
                self.rec.set_time("wall", timestamp=np.datetime64(int(m.capture_wall_ns), "ns"))
            if m.encoding == "jpeg":
                self.rec.log("tactile/image", self.rr.EncodedImage(contents=m.data, media_type="image/jpeg"))

    def event(self, text: str) -> None:
        with self._lock:
            self.rec.log("events", self.rr.TextLog(text))

    def tables(self, markdown: str) -> None:
        with self._lock:
            self.rec.log("tables", self.rr.TextDocument(markdown, media_type="text/markdown"), static=True)

    def close(self) -> None:
        self.rec.close()


def _result(rec: PushRecord, seed: int, direction: int, scene: str) -> TrialResult:
    frames = sorted(rec.frames)
    t = [(ns - rec.start_wall_ns) / 1e9 for ns, _ in frames]
    s = [v for _, v in frames]
    # The controller stamps telemetry with the frame's capture instant mapped onto the
    # workstation clock (NTP-style, --clock wall), a little off the sim's own stamp: pair
    # each truth frame with the nearest telemetry within half a frame period.
    stamps = np.array(sorted(rec.actions), dtype=np.int64)
    half_frame_ns = 1e9 / 60.0 / 2.0
    actions, last = [], 0.0
    s_est: list[float | None] = []
    for ns, _ in frames:
        est: float | None = None
        if stamps.size:
            i = int(np.clip(np.searchsorted(stamps, ns), 1, stamps.size - 1)) if stamps.size > 1 else 0
            j = min((i - 1, i), key=lambda k: abs(int(stamps[k]) - ns)) if stamps.size > 1 else 0
            if abs(int(stamps[j]) - ns) <= half_frame_ns:
                last = rec.actions[int(stamps[j])]
                est = rec.s_est.get(int(stamps[j]))
        actions.append(last)  # a frame without telemetry: the command in force held
        s_est.append(est)
    # Frames that arrived twice at the same stamp (never expected) would break monotonic time.
    keep = [i for i in range(len(t)) if i == 0 or t[i] > t[i - 1]]
    t, s, actions, s_est = ([x[i] for i in keep] for x in (t, s, actions, s_est))  # type: ignore[assignment]
    metrics = trial_metrics(t, s, actions)
    spec = TrialSpec(rec.controller, "linear", scene, rec.zone, rec.index - 1, seed + rec.index - 1,
                     direction)
    comp = float(np.mean(rec.compute_ms)) if rec.compute_ms else 0.0
    return TrialResult(spec=spec, metrics=metrics, t_s=t, s_true=s, action_rad_s=actions, s_est=s_est,
                       latency_ms=comp, measured_ms=list(rec.compute_ms))


def _connection(port: int) -> list[str]:
    return ["--listen", "tcp/127.0.0.1:0", "--connect", f"tcp/127.0.0.1:{port}"]


def run_demo(cfg: DemoConfig, say: Callable[[str], None] = print) -> int:
    """Run the demo; returns 0 when every push ran and every child exited 0."""
    started = time.monotonic()
    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{cfg.port}"
    viz = DemoViz(cfg.out_dir / "demo.rrd", cfg.rerun)
    if viz.serve_url:
        say(f"rerun: serving live on {viz.serve_url} (rerun --connect {viz.serve_url})")
    try:
        session_cm = open_session(ZenohSettings(listen=(endpoint,), connect=()))
    except Exception as exc:
        viz.close()
        say(f"demo: cannot listen on {endpoint} ({exc}); is another demo running? Use --port.")
        return 2
    demo = _DemoRun(cfg, say, viz, started + cfg.total_timeout_s)
    with session_cm as session:
        demo.run(session)
    return demo.finish(time.monotonic() - started)


class _DemoRun:
    """One demo: the finger agents, then per controller its ``run`` process and per zone the sim
    bridges (one per robot), each push scored; every child reaped whatever fails."""

    def __init__(self, cfg: DemoConfig, say: Callable[[str], None], viz: DemoViz, deadline: float) -> None:
        self.cfg, self.say, self.viz, self.deadline = cfg, say, viz, deadline
        self.logs = cfg.out_dir / "demo-logs"
        self.fleet = cfg.fingers > 1
        # A fleet's children start on the same cores at once (N bridges, N agents, N loops' graphs).
        self.startup_s = cfg.startup_timeout_s * max(1.0, cfg.fingers / 2)
        self.pairs = ([(f"finger{i}", f"panda{i}") for i in range(cfg.fingers)] if self.fleet
                      else [(keys.DEFAULT_FINGER_ID, keys.DEFAULT_ROBOT_ID)])
        self.procs = ProcessSet()
        self.results: dict[str, list[TrialResult]] = {f: [] for f, _ in self.pairs}
        self.failures: list[str] = []
        self.doubtful: list[str] = []  # pushes whose figures the controller's telemetry puts in doubt
        self.renderer = _trained_renderer(cfg.model)  # the bridges render what the model knows
        self.codes: dict[str, int] = {}

    def remaining(self, cap: float) -> float:
        return max(1.0, min(cap, self.deadline - time.monotonic()))

    def _log(self, name: str, finger: str) -> Path:
        return self.logs / (f"{name}-{finger}.log" if self.fleet else f"{name}.log")

    def run(self, session: Any) -> None:
        cfg = self.cfg
        listeners = {f: Listener(session, f, r, self.viz) for f, r in self.pairs}
        try:
            for finger, _ in self.pairs:
                edge = self.procs.start(f"finger-edge {finger}", python_command(
                    "finger_edge.cli", "run", "--source", "sim", "--finger-id", finger, "--width", "320",
                    "--height", "240", *_connection(cfg.port)), self._log("finger-edge", finger))
                self.say(f"started finger-edge run --source sim --finger-id {finger} (pid {edge.pid})")
            for finger, _ in self.pairs:
                wait_for(lambda f=finger: bool(alive_keys(session, keys.finger_alive(f), 0.5)),
                         self.remaining(self.startup_s),
                         f"the finger-edge agent's liveliness token ({finger})", self.procs)
            for controller in cfg.controllers:
                self._controller(session, listeners, controller)
        except (ChildFailed, TimeoutError, RuntimeError) as exc:
            self.failures.append(str(exc))
            self.say(f"demo: {exc}")
        finally:
            self.codes.update(self.procs.stop_all(cfg.stop_grace_s))
            for listener in listeners.values():
                listener.close()

    def _run_args(self, controller: str) -> list[str]:
        cfg = self.cfg
        args = ["run", "--controller", controller, "--clock", "wall"]
        if self.fleet:
            args += ["--fingers", ",".join(f for f, _ in self.pairs),
                     "--robots", ",".join(r for _, r in self.pairs)]
        else:
            args += ["--finger-id", self.pairs[0][0], "--robot-id", self.pairs[0][1]]
        if cfg.model is not None:
            args += ["--model", str(cfg.model)]
        if cfg.backend != "auto":
            args += ["--backend", cfg.backend]
        if cfg.controller_config is not None:
            args += ["--config", str(cfg.controller_config)]
        if cfg.run_rrd:
            args += ["--rerun", f"save:{cfg.out_dir / f'run-{controller}.rrd'}"]
        return args

    def _controller(self, session: Any, listeners: dict[str, Listener], controller: str) -> None:
        run = self.procs.start(f"run {controller}", python_command(
            "workstation.cli", *self._run_args(controller), *_connection(self.cfg.port)),
            self.logs / f"run-{controller}.log")
        self.say(f"started tfm-workstation run --controller {controller}"
                 + (f" --fingers {len(self.pairs)}" if self.fleet else "") + f" (pid {run.pid})")
        for zone in self.cfg.zones:
            self._zone(session, listeners, controller, zone)
        self.codes[f"run {controller} (pid {run.pid})"] = self.procs.stop(run, self.cfg.stop_grace_s)

    def _bridges(self, session: Any, listeners: dict[str, Listener], controller: str, zone: int) -> list[Any]:
        """One sim bridge per robot, up and answered by the controller's loops."""
        cfg = self.cfg
        bridges = []
        for finger, robot in self.pairs:
            name = f"bridge z{zone}" + (f" {robot}" if self.fleet else "")
            bridges.append(self.procs.start(name, python_command(
                "workstation.cli", "bridge", "--backend", "sim", "--clock", "realtime", "--scene",
                cfg.scene, "--zone", str(zone), "--seed", str(cfg.seed), "--robot-id", robot,
                "--finger-id", finger, "--renderer", self.renderer, *_connection(cfg.port)),
                self.logs / (f"bridge-{controller}-z{zone}" + (f"-{robot}" if self.fleet else "") + ".log")))
        for finger, robot in self.pairs:
            wait_for(lambda r=robot: bool(alive_keys(session, keys.robot_alive(r), 0.5)),
                     self.remaining(self.startup_s), f"the sim bridge's liveliness token ({robot})",
                     self.procs)
            # The controller answers frames once it is up and has its no-contact reference.
            seen = listeners[finger].telemetry_count()
            wait_for(lambda lst=listeners[finger], n=seen: lst.telemetry_count() >= n + 10,
                     self.remaining(self.startup_s),
                     f"telemetry from run --controller {controller} for {finger}", self.procs)
        return bridges

    def _zone(self, session: Any, listeners: dict[str, Listener], controller: str, zone: int) -> None:
        cfg = self.cfg
        bridges = self._bridges(session, listeners, controller, zone)
        for k in range(1, cfg.pushes + 1):
            recs = {f: PushRecord(controller, zone, k, finger=f if self.fleet else "") for f, _ in self.pairs}
            for finger, robot in self.pairs:  # every robot pushed at once: the fleet under load
                _start_push(session, robot, cfg, recs[finger], listeners[finger], self.procs,
                            time.monotonic() + self.remaining(cfg.push_timeout_s))
            for finger, _ in self.pairs:
                _finish_push(recs[finger], listeners[finger], self.procs, self.remaining(cfg.push_timeout_s))
            for finger, _ in self.pairs:
                self._score(finger, recs[finger])
        for bridge in bridges:
            self.codes[f"{bridge.name} (pid {bridge.pid})"] = self.procs.stop(bridge, cfg.stop_grace_s)

    def _score(self, finger: str, rec: PushRecord) -> None:
        r = _result(rec, self.cfg.seed, self.cfg.direction, self.cfg.scene)
        self.results[finger].append(r)
        m = r.metrics
        line = (f"{finger + ' ' if self.fleet else ''}{rec.controller:9s} zone {rec.zone} push {rec.index}: "
                f"max disp {m.max_disp:.3f}, slips {m.slips}, disp integral {m.disp_integral:.3f}, "
                f"action integral {m.action_integral:.3f}, "
                f"lost contact {'yes' if m.lost_contact else 'no'}, "
                f"compute {r.latency_ms:.1f} ms, {len(r.t_s)} frames")
        doubts = rec.doubts()
        if doubts:
            where = f"{finger + ' ' if self.fleet else ''}{rec.controller} zone {rec.zone} push {rec.index}"
            line += f"\n  [!] not a valid result: {'; '.join(doubts)}"
            self.doubtful.append(f"{where}: {'; '.join(doubts)}")
        self.say(line)
        self.viz.event(line)

    def finish(self, took_s: float) -> int:
        """The tables, demo.json and the closing line; 1 when anything failed."""
        out = self.cfg.out_dir
        bad = {name: rc for name, rc in self.codes.items() if rc != 0}
        for name, rc in self.codes.items():
            log.info("%s exited with %d", name, rc)
        pushes = sum(len(r) for r in self.results.values())
        if pushes:
            self._tables()
        self.viz.close()
        if bad:
            self.failures.append("children exited badly: "
                                 + ", ".join(f"{n} -> {rc}" for n, rc in bad.items()))
        wrote = f"{out / 'demo.rrd'}" + (f" and {out / 'demo.json'}" if pushes else "")
        ended = "cleanly" if not bad else "with errors (see demo-logs/)"
        self.say(f"demo: {pushes} pushes in {took_s:.0f} s; wrote {wrote}; "
                 f"{len(self.codes)} processes ended {ended}")
        if self.doubtful:
            self.say(f"demo: {len(self.doubtful)} result(s) flagged [!], not the controller's own: "
                     + "; ".join(self.doubtful) + ". Rerun on a quieter machine; a contact never detected "
                     "on a quiet one is the contact score's ([contact] in docs/controller.md).")
        for f in self.failures:
            print(f"demo: {f}", file=sys.stderr)
        return 1 if self.failures else 0

    def _tables(self) -> None:
        """One comparison per finger; demo.json is the first finger's (the contract's object),
        and a fleet also writes demo-<finger>.json for each."""
        out = self.cfg.out_dir
        note = ("Ours: ground-truth s from the sim on the realtime clock (one run of the demo), "
                "mean ± standard error; thesis: real robot. Comp. time: the controller's measured "
                "mean ms per step.")
        for i, (finger, robot) in enumerate(self.pairs):
            results = self.results[finger]
            if not results:
                continue
            tables = render_tables(results, note=note)
            self.viz.tables(tables if not self.fleet else f"## {finger} ({robot})\n\n{tables}")
            who = f" {finger} on {robot}" if self.fleet else ""
            self.say(f"\nComparison{who} (ground-truth s from the sim, realtime clock; thesis beside):\n")
            self.say(tables)
            if i == 0:
                write_json(out / "demo.json", experiment_json(self.cfg.seed, results))
            if self.fleet:
                write_json(out / f"demo-{finger}.json", experiment_json(self.cfg.seed, results))


def _start_push(session: Any, robot_id: str, cfg: DemoConfig, rec: PushRecord, listener: Listener,
                procs: ProcessSet, deadline: float) -> None:
    """Ask ``robot_id``'s bridge for the push (again while it is busy) and start collecting."""
    spec = PushSpec("linear", cfg.distance_m, cfg.duration_s, cfg.direction)
    reply: PushReply | None = None
    while reply is None:
        result = query(session, keys.robot_push(robot_id), PushRequest(spec, requested_by="demo"),
                       expect=PushReply, timeout_s=2.0)
        if result.replies:
            reply = result.replies[0]
            if not reply.accepted:
                if reply.reason.startswith("busy") and time.monotonic() < deadline:
                    reply = None
                    time.sleep(0.1)
                    continue
                raise RuntimeError(f"the bridge of {robot_id} rejected the push: {reply.reason}")
        elif time.monotonic() > deadline:
            raise TimeoutError(f"no reply from {robot_id}'s push queryable: {result.errors}")
        procs.check_alive()
    rec.push_id, rec.start_wall_ns = reply.push_id, reply.start_wall_ns
    listener.begin(rec)


def _finish_push(rec: PushRecord, listener: Listener, procs: ProcessSet, timeout_s: float) -> None:
    wait_for(lambda: rec.done, timeout_s, f"push {rec.push_id} to finish", procs)
    listener.begin(PushRecord(rec.controller, rec.zone, 0))  # stop collecting into the finished push


def _trained_renderer(model: Path | None) -> str:
    """The renderer the demo's model folder was trained on (its manifest), so its bridges draw
    the frames that model knows."""
    from workstation.models import DEFAULT_MODEL_DIR
    from workstation.sim.scene import folder_renderer

    return folder_renderer(model or DEFAULT_MODEL_DIR)


def _push(session: Any, robot_id: str, cfg: DemoConfig, rec: PushRecord, listener: Listener,
          procs: ProcessSet, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    _start_push(session, robot_id, cfg, rec, listener, procs, deadline)
    _finish_push(rec, listener, procs, max(1.0, deadline - time.monotonic()))
