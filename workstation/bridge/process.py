"""The bridge process: a 1 kHz motion loop between Zenoh and a robot backend.

Per control period: start a requested push (at rest), ask the motion generator
for the limited twist, publish :class:`protocol.RobotState`, hand the twist to
the backend, advance it. A backend with a camera (the sim) also renders at
``camera_rate_hz`` of sim time and publishes :class:`protocol.SimCameraFrame`.

Clocks (docs/INTERFACES.md, "Clocks in simulation"): a simulated backend runs
on the bridge's sim clock, and every stamp is ``epoch_wall_ns + sim_time_ns``.

- ``realtime``: each period waits for its absolute deadline on the monotonic clock.
  Commands take effect on arrival. When the machine stalls the loop by more than
  ``max_lag_periods``, the sim cannot skip physics: its stamps jump forward to the
  wall clock instead (``clock_jumps``), so they stay close to it.
- ``lockstep``: while a push runs, the loop does not wait on the wall clock;
  after each camera frame it waits until the YawCommand answering that frame
  arrives (matched on ``frame_capture_wall_ns == frame.stamp_wall_ns``) or
  ``lockstep_timeout_ms`` passes (counted). The command then takes effect at its
  own ``stamp_wall_ns`` on the sim clock, so the controller's compute latency is
  applied as a delay. Outside a push the loop is paced like ``realtime``
  (nothing moves, so there is nothing to keep in step).

Camera frames are scheduled from the start of each push (a frame at push time
0, then every 1/60 s), so every push sees the same frame phase whatever the
wall-clock moment it was requested.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import zenoh

from protocol import keys
from protocol.clock import mono_ns, wall_ns
from protocol.codec import DecodeError, Message
from protocol.messages import PushReply, PushRequest, PushSpec, RobotState, SimCameraFrame, YawCommand
from protocol.transport import (
    MessagePublisher,
    Subscription,
    ZenohSettings,
    decode_payload,
    liveliness_token,
    open_session,
)
from workstation.bridge.backend import CameraBackend, RobotBackend
from workstation.bridge.limits import Limits
from workstation.bridge.motion import MotionGenerator, MotionOutput, check_push
from workstation.bridge.pacing import DeadlineScheduler
from workstation.bridge.watchdog import CommandWatchdog
from workstation.geometry import quat_to_euler_zyx

log = logging.getLogger(__name__)

CLOCKS = ("realtime", "lockstep")


class _BlockingPublisher:
    """Express, INTERACTIVE_HIGH like a live stream, but blocks rather than drops."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.key = key
        self.sent = 0
        self._pub = session.declare_publisher(key, express=True,
                                              congestion_control=zenoh.CongestionControl.BLOCK,
                                              priority=zenoh.Priority.INTERACTIVE_HIGH)

    def put(self, msg: Message) -> None:
        self._pub.put(msg.encode())
        self.sent += 1

    def close(self) -> None:
        self._pub.undeclare()


class BackendConnectError(RuntimeError):
    """The backend could not connect (no robot at that address, MuJoCo missing, ...)."""


@dataclass(frozen=True)
class BridgeConfig:
    """The ``[bridge]`` table."""

    robot_id: str = keys.DEFAULT_ROBOT_ID
    finger_id: str = keys.DEFAULT_FINGER_ID  # whose sim camera this bridge publishes
    rate_hz: float = 1000.0  # motion loop and RobotState rate
    clock: str = "realtime"  # realtime | lockstep (simulated backends only)
    camera_rate_hz: float = 60.0  # sim camera, in sim time
    lockstep_timeout_ms: float = 1000.0  # real time to wait for the answer to a frame
    # >= 0: apply every lockstep answer this long after its frame instead of at the
    # command's own stamp (removes the machine's compute time from the result).
    lockstep_delay_ms: float = -1.0
    command_future_ms: float = 2000.0  # commands stamped further ahead are rejected
    stop_time_s: float = 0.2  # how long a stop ramps the reference out
    max_stop_s: float = 3.0  # give up waiting for rest after a stop (then disconnect anyway)
    max_lag_periods: int = 50  # realtime: periods of lag before the schedule moves on
    # 1-99: run the motion loop thread SCHED_FIFO at this priority (needs rtprio rights, as
    # libfranka does); 0: ordinary scheduling. Falls back to ordinary with a warning.
    realtime_priority: int = 0

    def __post_init__(self) -> None:
        keys.robot(self.robot_id, "state")
        keys.sim_camera(self.finger_id)
        if self.clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, got {self.clock!r}")
        if not (10.0 <= self.rate_hz <= 10000.0):
            raise ValueError(f"rate_hz must be in [10, 10000], got {self.rate_hz}")
        if not (0.0 < self.camera_rate_hz <= self.rate_hz):
            raise ValueError(f"camera_rate_hz must be in (0, rate_hz], got {self.camera_rate_hz}")
        if self.lockstep_timeout_ms <= 0 or self.stop_time_s <= 0 or self.max_stop_s < self.stop_time_s:
            raise ValueError("lockstep_timeout_ms and stop_time_s must be > 0, max_stop_s >= stop_time_s")
        if self.max_lag_periods < 1:
            raise ValueError("max_lag_periods must be >= 1")
        if not 0 <= self.realtime_priority <= 99:
            raise ValueError(f"realtime_priority must be in [0, 99], got {self.realtime_priority}")


@dataclass
class BridgeReport:
    steps: int = 0
    sim_time_s: float = 0.0
    pushes: int = 0
    frames: int = 0
    lockstep_waits: int = 0
    lockstep_timeouts: int = 0
    late_periods: int = 0
    slips: int = 0
    clock_jumps: int = 0  # realtime sim: stamps moved on after the machine stalled the loop
    stopped_at_rest: bool = False
    commands: dict[str, int] = field(default_factory=dict)


class Bridge:
    """Runs the loop until ``duration_s`` (bridge clock) or :meth:`request_stop`."""

    def __init__(self, backend: RobotBackend, config: BridgeConfig, limits: Limits,
                 zenoh_settings: ZenohSettings) -> None:
        if config.clock == "lockstep" and not backend.simulated:
            raise ValueError(f"the lockstep clock needs a simulated backend, not {backend.name!r}")
        self.backend = backend
        self.config = config
        self.limits = limits
        self.zenoh_settings = zenoh_settings
        self.period_ns = round(1e9 / config.rate_hz)
        self.dt_s = self.period_ns / 1e9
        self.watchdog = CommandWatchdog(config.robot_id, limits.yaw_rate_rad_s,
                                        limits.absurd_yaw_rate_rad_s, config.command_future_ms,
                                        apply_on_receipt=config.clock == "realtime")
        self.motion = MotionGenerator(limits, self.watchdog, self.dt_s, config.stop_time_s)
        self.report = BridgeReport()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._pending: tuple[PushSpec, int] | None = None
        self._next_push_id = 1
        self._error = ""
        self._now_ns = 0  # bridge clock (stamp) of the current period
        self._next_start_ns = 0  # stamp at which a push accepted now would start
        self._answered = threading.Event()
        self._last_state: RobotState | None = None
        camera = isinstance(backend, CameraBackend) and backend.camera_enabled
        self._camera: CameraBackend | None = backend if camera else None  # type: ignore[assignment]

    # -- called from Zenoh threads -------------------------------------------------

    def request_stop(self) -> None:
        """Begin a smooth stop; the loop exits once at rest (signal-safe: sets an event)."""
        self._stop.set()
        self._answered.set()

    def _on_command(self, msg: Any) -> None:
        cmd: YawCommand = msg
        if (self.config.clock == "lockstep" and self.config.lockstep_delay_ms >= 0
                and cmd.frame_capture_wall_ns > 0):
            cmd = replace(cmd, stamp_wall_ns=cmd.frame_capture_wall_ns
                          + round(self.config.lockstep_delay_ms * 1e6))
        self.watchdog.submit(cmd, self._now_ns)
        self._answered.set()

    def _decide_push(self, raw: bytes) -> PushReply:
        def reject(reason: str) -> PushReply:
            return PushReply(accepted=False, reason=reason, push_id=0, start_wall_ns=0)

        try:
            request = decode_payload(raw, PushRequest)
        except DecodeError as exc:
            return reject(f"bad parameters: {exc}")
        with self._lock:
            if self._error or self.motion.phase == "error":
                return reject(f"robot in error: {self._error or 'unknown'}")
            if self._stop.is_set():
                return reject("busy: the bridge is shutting down")
            if self._pending is not None or self.motion.busy:
                return reject(f"busy: push {self.motion.push_id} is {self.motion.phase}")
            why = check_push(request.spec, self.limits)
            if why:
                return reject(f"bad parameters: {why}")
            push_id = self._next_push_id
            self._next_push_id += 1
            self._pending = (request.spec, push_id)
            start = self._next_start_ns
        log.info("push %d accepted from %s: %s", push_id, request.requested_by, request.spec)
        return PushReply(accepted=True, reason="", push_id=push_id, start_wall_ns=start)

    def _on_push_query(self, query: zenoh.Query) -> None:
        raw = bytes(query.payload.to_bytes()) if query.payload is not None else b""
        try:
            reply = self._decide_push(raw)
        except Exception as exc:  # a reply must always go back, whatever failed
            log.exception("push handler failed")
            reply = PushReply(accepted=False, reason=f"robot in error: {exc}", push_id=0, start_wall_ns=0)
        query.reply(keys.robot_push(self.config.robot_id), reply.encode())

    # -- the loop ------------------------------------------------------------------

    def run(self, duration_s: float = 0.0) -> BridgeReport:
        cfg = self.config
        with open_session(self.zenoh_settings) as session:
            # Lockstep has no real robot to keep in time, so there the state stream blocks
            # instead of dropping when the link is congested: recorders get every state.
            lockstep = cfg.clock == "lockstep"
            state_pub = MessagePublisher(session, keys.robot_state(cfg.robot_id), live=not lockstep,
                                         control=lockstep)
            # The sim camera never drops (the sim finger source is lossless, INTERFACES.md; in
            # lockstep a lost frame would cost a timeout); at the state stream's priority so the
            # large frames cannot overtake the states.
            cam_pub = _BlockingPublisher(session, keys.sim_camera(cfg.finger_id))
            queryable = session.declare_queryable(keys.robot_push(cfg.robot_id), self._on_push_query)
            sub = Subscription(session, keys.robot_cmd(cfg.robot_id), self._on_command, YawCommand)
            try:
                with liveliness_token(session, keys.robot_alive(cfg.robot_id)):
                    self._loop(state_pub, cam_pub, duration_s)
                    if self._last_state is not None:
                        # The stream drops under load; the final state must reach everyone.
                        # Same priority and express as the stream, so it cannot overtake the states
                        # before it; only the congestion policy differs.
                        priority = zenoh.Priority.REAL_TIME if lockstep else zenoh.Priority.INTERACTIVE_HIGH
                        session.put(keys.robot_state(cfg.robot_id), self._last_state.encode(),
                                    congestion_control=zenoh.CongestionControl.BLOCK,
                                    priority=priority, express=True)
            finally:
                sub.close()
                queryable.undeclare()
                cam_pub.close()
                state_pub.close()
        return self.report

    def _loop(self, state_pub: MessagePublisher, cam_pub: _BlockingPublisher, duration_s: float) -> None:
        cfg, backend = self.config, self.backend
        try:
            backend.connect()
        except Exception as exc:  # a missing robot or MuJoCo is an error to report, not a traceback
            raise BackendConnectError(f"{backend.name} backend: cannot connect: {exc}") from exc
        if cfg.realtime_priority > 0:
            try:
                # pid 0 = the calling thread on Linux: only the motion loop, not Zenoh's threads.
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(cfg.realtime_priority))
                log.info("motion loop runs SCHED_FIFO priority %d", cfg.realtime_priority)
            except (OSError, AttributeError) as exc:
                log.warning("cannot get real-time priority (%s); running with ordinary scheduling", exc)
        simulated = backend.simulated
        epoch_wall, epoch_mono = wall_ns(), mono_ns()
        frame_period_ns = 1e9 / cfg.camera_rate_hz
        frame_origin_ns, frame_index, frame_seq = 0, 0, 0
        sim_ns = 0
        seq = 0
        sched = DeadlineScheduler(self.period_ns, cfg.max_lag_periods)
        stop_started_ns: int | None = None
        paced = True
        try:
            while True:
                if simulated:
                    stamp_wall, stamp_mono = epoch_wall + sim_ns, epoch_mono + sim_ns
                else:
                    stamp_wall, stamp_mono = wall_ns(), mono_ns()
                self._now_ns = stamp_wall
                elapsed_ns = sim_ns if simulated else stamp_mono - epoch_mono
                if duration_s > 0 and elapsed_ns >= duration_s * 1e9:
                    self._stop.set()
                if self._stop.is_set() and stop_started_ns is None:
                    stop_started_ns = elapsed_ns
                    with self._lock:
                        self._pending = None
                        self.motion.stop()
                    log.info("stopping: ramping out the motion")

                error = backend.error()
                started = False
                with self._lock:
                    if error and not self._error:
                        log.error("robot in error: %s", error)
                        self._error = error
                        self.motion.set_error()
                    to_start = None
                    if self._pending is not None and not self.motion.busy and not self._error:
                        to_start = self._pending  # stays pending (so: busy) until it has started
                    # A push accepted from here on starts in the next period.
                    self._next_start_ns = stamp_wall + self.period_ns
                if to_start is not None:
                    spec, push_id = to_start
                    # Outside the lock: a fresh sim world takes a few hundred ms to build, and
                    # commands and queries must not wait for it.
                    backend.on_push(spec, push_id)
                    with self._lock:
                        self._pending = None
                        self.watchdog.clear()
                        self.motion.start_push(spec, push_id)
                        self.report.pushes += 1
                        started = True
                if started:
                    frame_origin_ns, frame_index = sim_ns, 0
                pose = backend.pose()
                position, quat = pose.as_arrays()
                with self._lock:
                    out = self.motion.step(quat, stamp_wall)
                state_pub.put(self._state(seq, stamp_wall, stamp_mono, position, quat, out))
                seq += 1

                pushing = out.phase == "pushing"
                if self._camera is not None and sim_ns >= frame_origin_ns + frame_index * frame_period_ns:
                    self._publish_frame(cam_pub, frame_seq, sim_ns, stamp_wall)
                    frame_seq += 1
                    frame_index += 1
                    if cfg.clock == "lockstep" and pushing and not self._stop.is_set():
                        self._wait_answer(stamp_wall)

                backend.apply_twist(out.linear_m_s, out.angular_rad_s, self.dt_s)
                backend.step(self.dt_s)
                sim_ns += self.period_ns
                self.report.steps += 1

                if stop_started_ns is not None:
                    if self.motion.at_rest and out.phase in ("done", "idle", "error"):
                        self.report.stopped_at_rest = True
                        break
                    if elapsed_ns - stop_started_ns > cfg.max_stop_s * 1e9:
                        log.error("not at rest %.1f s after the stop; disconnecting", cfg.max_stop_s)
                        break
                free_run = cfg.clock == "lockstep" and out.phase in ("pushing", "stopping")
                if free_run:
                    paced = False
                else:
                    if not paced:
                        sched.rebase()
                        paced = True
                    sched.wait()
                    if simulated and cfg.clock == "realtime":
                        # The sim cannot skip physics when the machine stalls; keep its stamps near
                        # the wall clock instead, so commands' validity is judged on present time.
                        drift = wall_ns() - (epoch_wall + sim_ns)
                        if drift > cfg.max_lag_periods * self.period_ns:
                            epoch_wall += drift
                            epoch_mono += drift
                            self.report.clock_jumps += 1
            # The state after the last step, at rest: sent reliably by run() once the loop is over.
            position, quat = backend.pose().as_arrays()
            if simulated:
                stamp_wall, stamp_mono = epoch_wall + sim_ns, epoch_mono + sim_ns
            else:
                stamp_wall, stamp_mono = wall_ns(), mono_ns()
            lim = self.motion.limiter
            rest = MotionOutput(lim.linear.v.copy(), lim.angular.v.copy(), float(lim.angular.v[2]),
                                self.motion.phase, self.motion.push_t_s)
            self._last_state = self._state(seq, stamp_wall, stamp_mono, position, quat, rest)
        finally:
            backend.disconnect()
            self.report.sim_time_s = sim_ns / 1e9
            self.report.late_periods, self.report.slips = sched.late, sched.slips
            self.report.frames = frame_seq
            st = self.watchdog.stats
            self.report.commands = {"accepted": st.accepted, "rejected": st.rejected,
                                    "stale": st.stale, "expired": st.expired, "clamped": st.clamped}
            log.info("bridge finished: %s", self.report)

    def _wait_answer(self, stamp_wall: int) -> None:
        self.report.lockstep_waits += 1
        deadline = time.monotonic() + self.config.lockstep_timeout_ms / 1e3
        # The callback records a command in the watchdog *before* setting the event, so
        # re-checking after every wake-up cannot miss an answer.
        while not self.watchdog.answered(stamp_wall) and not self._stop.is_set():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self.report.lockstep_timeouts += 1
                log.warning("lockstep: no answer to the frame stamped %d within %.0f ms",
                            stamp_wall, self.config.lockstep_timeout_ms)
                break
            self._answered.wait(remaining)
            self._answered.clear()

    def _publish_frame(self, pub: _BlockingPublisher, seq: int, sim_ns: int, stamp_wall: int) -> None:
        assert self._camera is not None
        image = np.ascontiguousarray(self._camera.render(), dtype=np.uint8)
        truth = self._camera.contact()
        h, w = image.shape[:2]
        s = truth.s if truth.s is None else min(1.0, max(0.0, float(truth.s)))
        force = float(truth.normal_force_n)
        pub.put(SimCameraFrame(
            finger_id=self.config.finger_id, seq=seq, sim_time_ns=sim_ns, stamp_wall_ns=stamp_wall,
            encoding="bgr8", width=w, height=h, data=image.tobytes(), in_contact=bool(truth.in_contact),
            contact_s=s, normal_force_n=force if math.isfinite(force) and force > 0 else 0.0,
            contact_lost=bool(truth.lost), push_id=self.motion.push_id))

    def _state(self, seq: int, stamp_wall: int, stamp_mono: int, position: np.ndarray,
               quat: np.ndarray, out: MotionOutput) -> RobotState:
        def t3(a: np.ndarray) -> tuple[float, float, float]:
            return (float(a[0]), float(a[1]), float(a[2]))

        return RobotState(
            robot_id=self.config.robot_id, seq=seq, stamp_wall_ns=stamp_wall, stamp_mono_ns=stamp_mono,
            position_m=t3(position),
            orientation_xyzw=(float(quat[0]), float(quat[1]), float(quat[2]), float(quat[3])),
            euler_zyx_rad=t3(quat_to_euler_zyx(quat)), linear_velocity_m_s=t3(out.linear_m_s),
            angular_velocity_rad_s=t3(out.angular_rad_s), push_id=self.motion.push_id,
            push_phase=out.phase, push_t_s=out.push_t_s, push=self.motion.spec,
            yaw_rate_rad_s=out.yaw_rate_rad_s)
