"""A fleet's controller: one :class:`LiveController` per finger, in one process and one session.

Each finger's loop keeps its own receive queue, sync, guards, liveliness watches and
inference thread, so a finger that stalls or dies never delays another's commands: the only
things the loops share are a robot's :class:`CommandChannel` (fingers on one robot) and the
:class:`workstation.models.batching.BatchedPredictor`, whose wait for a missing finger is
bounded by its window and stops once that finger has not asked for ``active_s``.

Why prediction runs in the controller process and not as a Zenoh query service: the frames
are decoded here already, and a query would add a round trip and a second copy of every
context window over the network to a step whose budget is one frame period. A lab that
wants a GPU to serve a row of robots runs this controller on the GPU machine (the fingers'
frames reach it over Zenoh as they reach any controller): "prediction where the compute is"
is a matter of where this process runs.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from typing import Any

import zenoh

from workstation.fleet import FleetMap
from workstation.live.runner import CommandChannel, LiveController

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FleetOptions:
    """What every finger's :class:`LiveController` is built with."""

    clock: str = "wall"
    controller_name: str = "open-loop"
    frame_queue: int = 16


class FleetController:
    """Starts and stops one loop per finger of ``fleet``; ``loops[finger]`` is each one."""

    def __init__(self, session: zenoh.Session, fleet: FleetMap, make_loop: Any, *,
                 sync_config: Any = None, options: FleetOptions | None = None,
                 viz_for: Any = None) -> None:
        """``make_loop(finger_id)`` builds the finger's ControlLoop (its own state, and its own
        client of a shared predictor); ``viz_for(finger_id)`` its Rerun logger or None."""
        opts = options or FleetOptions()
        self.fleet = fleet
        self.session = session
        self.channels = {r: CommandChannel(session, r) for r in fleet.robots}
        self.loops: dict[str, LiveController] = {}
        for finger, robot in fleet.pairs:
            self.loops[finger] = LiveController(
                session, make_loop(finger), finger_id=finger, robot_id=robot, sync_config=sync_config,
                clock=opts.clock, viz=viz_for(finger) if viz_for is not None else None,
                controller_name=opts.controller_name, frame_queue=opts.frame_queue,
                commands=self.channels[robot])
        self._started = False
        self._lock = threading.Lock()

    def start(self) -> None:
        with self._lock:
            for live in self.loops.values():
                live.start()
            self._started = True
        for finger, robot in self.fleet.pairs:
            log.info("finger %s -> robot %s", finger, robot)

    def stop(self) -> None:
        """Every loop stopped (each commands its robot to rest); idempotent."""
        with self._lock:
            if not self._started:
                return
            self._started = False
        for live in self.loops.values():
            try:
                live.stop()
            except Exception:  # one loop failing to stop must not leave the others running
                log.exception("stopping the loop of %s failed", live.finger_id)

    def __enter__(self) -> FleetController:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def commands(self) -> dict[str, int]:
        """Commands sent so far, by finger."""
        return {f: live.stats.commands for f, live in self.loops.items()}


# -- start-up: can the predictor keep up? -------------------------------------------------------
STARTUP_STEPS = 12  # timed predictor calls at start-up (the graphs are warm by then)
STARTUP_BUDGET_S = 0.5  # ... or fewer, once this much time went on them
FRAME_PERIOD_S = 1 / 60  # the cameras' nominal rate; the loop measures the real one later


def measure_step_ms(stack: Any, steps: int = STARTUP_STEPS) -> float | None:
    """p50 of the prediction the configured controller makes per frame (the CLM on the frame,
    plus the drift head or the TFM step for d-FPC), on inputs of the right shape; None without
    models. The controller's own measure of itself, before the first frame arrives."""
    import time

    import numpy as np

    models = stack.models
    if models is None:
        return None
    predictor, c, h = models.predictor, models.context, models.horizon
    rng = np.random.default_rng(0)
    frames = rng.random((c, 3, 64, 64), dtype=np.float32)
    reference = rng.random((3, 64, 64), dtype=np.float32)
    poses = np.zeros((c + h, 6), np.float32)
    kind, source = stack.controller.kind, stack.controller.dfpc_s_hat

    def one() -> None:
        predictor.locate(frames[-1:], reference)
        if kind == "dfpc" and source == "drift":
            predictor.drift(frames, reference)
        elif kind == "dfpc":
            predictor.step(frames, poses, reference)

    # Bounded in time as well as count: a slow predictor (eager, a loaded machine) must not hold
    # the start for long; the graphs are warm already, so the first call is a fair sample.
    samples: list[float] = []
    budget_end = time.perf_counter() + STARTUP_BUDGET_S
    for i in range(steps):
        frames[-1] = rng.random((3, 64, 64), dtype=np.float32) if i % 2 else frames[0]  # no cache hit
        t0 = time.perf_counter()
        one()
        samples.append((time.perf_counter() - t0) * 1e3)
        if time.perf_counter() > budget_end:
            break
    return float(np.percentile(samples, 50))


def check_step_time(stack: Any, fingers: int = 1, frame_period_s: float = FRAME_PERIOD_S, *,
                    warn: bool = True) -> float | None:
    """Measure the step at start-up and warn (unless ``warn`` is False: the caller has a
    fallback to try) when ``fingers`` of them (unbatched, the worst case) do not fit in a frame
    period; returns the p50 (ms)."""
    ms = measure_step_ms(stack)
    if ms is None:
        return None
    budget = frame_period_s * 1e3
    what = _what(stack)
    if ms * fingers > budget:
        if warn:
            log.warning("the predictor cannot keep up with the frame rate: %s takes %.1f ms p50 a "
                        "frame x %d finger(s) = %.1f ms against a %.1f ms frame period; frames will "
                        "be skipped (choose a smaller model, fewer fingers per process, or faster "
                        "hardware: docs/fleet.md)", what, ms, fingers, ms * fingers, budget)
    else:
        log.info("start-up step: %s %.2f ms p50 a frame (x %d finger(s) within the %.1f ms frame "
                 "period)", what, ms, fingers, budget)
    return ms


def _what(stack: Any) -> str:
    models = stack.models
    where = f" from {models.path}" if getattr(models, "path", None) is not None else ""
    return f"{stack.controller.kind} prediction{where} on {models.backend} {models.precision}"


def runs_the_tfm(stack: Any) -> bool:
    """Whether the configured controller runs the TFM's step each frame (the thesis's chain)."""
    return "step" in stack.graphs()


def pick_for_frame_rate(stack: Any, fallback: Any, fingers: int = 1,
                        frame_period_s: float | None = None, *, may_switch: bool = True) -> Any:
    """The start-up check, with a choice: measure the configured predictor and, when it cannot
    keep up, runs the TFM's step and ``may_switch`` (the user named no model folder), build
    ``fallback()`` (a warm stack with the shipped smaller TFM, or None), measure it too and keep
    the faster of the two. The choice and both figures go to the log; an explicit ``--model``
    is never replaced, only warned about. ``frame_period_s`` defaults to the cameras' nominal
    ``FRAME_PERIOD_S``."""
    if frame_period_s is None:
        frame_period_s = FRAME_PERIOD_S
    switchable = may_switch and stack.models is not None and runs_the_tfm(stack)
    ms = check_step_time(stack, fingers, frame_period_s, warn=not switchable)
    budget = frame_period_s * 1e3
    if not switchable or ms is None or ms * fingers <= budget:
        return stack
    other = fallback()
    other_ms = None if other is None else check_step_time(other, fingers, frame_period_s, warn=False)
    if other is None or other_ms is None or other_ms >= ms:
        log.warning("the predictor cannot keep up with the frame rate: %s takes %.1f ms p50 a frame "
                    "x %d finger(s) against a %.1f ms frame period, and no smaller TFM is faster%s; "
                    "frames will be skipped (docs/fleet.md)", _what(stack), ms, fingers, budget,
                    "" if other_ms is None else f" ({other_ms:.1f} ms)")
        return stack
    fits = other_ms * fingers <= budget
    log.warning("picked the smaller TFM: %s takes %.1f ms p50 a frame x %d finger(s), more than "
                "the %.1f ms frame period; %s takes %.1f ms%s (pass --model to keep a folder "
                "whatever its speed; docs/fleet.md)", _what(stack), ms, fingers, budget,
                _what(other), other_ms, "" if fits else ", still too slow: frames will be skipped")
    return other


# -- `tfm-workstation run --fingers ...` ------------------------------------------------------
PUSH_AFTER_REFERENCE_STEPS = 5  # as run's single loop: the states are flowing by then


class FleetRun:
    """``run`` for a fleet: the models loaded once, one batched predictor, one loop per finger."""

    def __init__(self, fleet: FleetMap, stack: Any, sync_config: Any, specs: list[Any],
                 window_s: float, args: Any) -> None:
        from workstation.models.batching import BatchedPredictor

        self.fleet, self.stack, self.sync_config, self.args = fleet, stack, sync_config, args
        self.specs = specs
        self.batcher = None if stack.models is None else BatchedPredictor(stack.models.predictor, window_s)
        if self.batcher is not None:
            self.batcher.warm_up(stack.graphs())  # the batched twins too, before the first frame
        self.viz: dict[str, Any] = {}

    def make_loop(self, finger: str) -> Any:
        from dataclasses import replace

        from workstation.control.stack import build_stack

        if self.batcher is None:
            return self.stack.loop()
        models = replace(self.stack.models, predictor=self.batcher.client())
        return build_stack(models, self.stack.controller, self.stack.contact).loop()

    def viz_for(self, finger: str) -> Any:
        from dataclasses import replace

        from workstation.viz.rerun_log import RerunLogger

        specs = [replace(s, path=s.path.with_name(f"{s.path.stem}-{finger}{s.path.suffix or '.rrd'}"))
                 if s.kind == "save" and s.path is not None else s for s in self.specs]
        logger = RerunLogger(specs, finger_id=finger, horizon=self.stack.loop_config.horizon)
        self.viz[finger] = logger
        return logger

    def serve(self, zenoh_settings: Any, stop: threading.Event) -> None:
        from protocol.transport import open_session
        from workstation.live.memory import MemoryKeeper

        memory = MemoryKeeper()
        memory.start()
        try:
            with open_session(zenoh_settings) as session:
                ctrl = FleetController(session, self.fleet, self.make_loop, sync_config=self.sync_config,
                                       options=FleetOptions(clock=self.args.clock,
                                                            controller_name=self.stack.controller.kind),
                                       viz_for=self.viz_for)
                ctrl.start()
                log.info("running %s on a fleet of %d fingers and %d robots (sync %s, clock %s)",
                         self.stack.controller.kind, len(self.fleet.pairs), len(self.fleet.robots),
                         self.sync_config.policy, self.args.clock)
                try:
                    self._wait(session, ctrl, stop)
                finally:
                    ctrl.stop()
                self._summary(ctrl)
        finally:
            memory.stop()
            log.info("memory: %s", memory.summary())
            for logger in self.viz.values():
                logger.close()

    def _wait(self, session: Any, ctrl: FleetController, stop: threading.Event) -> None:
        import time

        from workstation.commands.run import _request_push

        deadline = None if self.args.duration_s is None else time.monotonic() + self.args.duration_s
        pending = set(self.fleet.robots) if self.args.push is not None else set()
        ref_frames = self.stack.contact.reference_frames
        while not stop.is_set():
            for robot in sorted(pending):
                loops = [ctrl.loops[f] for f in self.fleet.fingers_of(robot)]
                if all(lv.loop.contact.reference is not None
                       and lv.stats.steps > ref_frames + PUSH_AFTER_REFERENCE_STEPS for lv in loops):
                    _request_push(session, robot, self.args.push)
                    pending.discard(robot)
            remaining = 0.5 if deadline is None else deadline - time.monotonic()
            if remaining <= 0:
                break
            stop.wait(min(0.1 if pending else 0.5, remaining))

    def _summary(self, ctrl: FleetController) -> None:
        for finger, live in ctrl.loops.items():
            st = live.stats
            log.info("%s -> %s: %d frames, %d steps, %d skipped, %d lapsed, %d decode errors, "
                     "%d bad messages, %d refused, %d commands, compute p50 %.2f ms", finger,
                     live.robot_id, st.frames, st.steps, st.skipped, st.lapsed, st.decode_errors,
                     live.bad_messages, live.refused, st.commands, st.compute_ms.percentile(50))
        if self.batcher is not None:
            log.info("batched prediction: %s", self.batcher.stats.summary())
