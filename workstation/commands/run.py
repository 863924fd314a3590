"""``tfm-workstation run``: the live controller (sync -> TFM -> CLM -> d-FPC/PD/open loop).

    tfm-workstation run --controller dfpc --model workstation/models/default \\
        --finger-id finger0 --robot-id panda0 --rerun spawn
    tfm-workstation run --controller pd --clock sim --rerun save:runs/pd.rrd --duration-s 30 \\
        --push linear:0.05:2.0:+1
    tfm-workstation run --controller dfpc --rerun serve --connect tcp/192.168.1.20:7447
    tfm-workstation run --controller dfpc --fingers finger0,finger1,finger2 --robots panda0,panda1,panda1

Subscribes to the finger's frames and the bridge's robot state, answers every
frame it acts on with a YawCommand on ``tfm/robot/{robot_id}/cmd`` and publishes
ControlTelemetry on ``tfm/ctrl/{finger_id}/telemetry``. The controller's gains are the
ones the model folder ships (its controller.toml, the tuned gains every table reports);
``--config FILE`` (TOML) lays ``[controller]`` and ``[contact]`` keys over them and takes
``[sync]`` and ``[zenoh]`` tables; flags win. A fleet (``--fingers``/``--robots`` or a ``[fleet]``
table, docs/fleet.md) runs one independent loop per finger in this process, with one batched
predictor for all of them.
SIGINT/SIGTERM: a zero yaw command, the Rerun file flushed and closed, exit 0. While no
frame arrives the log says so every few seconds; a run that ends with no frame at all
exits 3 (nothing was controlled: the finger or the bridge was not up).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from dataclasses import replace
from typing import TYPE_CHECKING, Any

from protocol import keys
from protocol.transport import add_connection_args
from workstation.commands.common import add_push_arg, parse_push
from workstation.models import model_folder

__all__ = ["add_parser", "parse_push", "run"]

if TYPE_CHECKING:
    from workstation.control.loop import ControlLoop
    from workstation.control.stack import ControlStack

log = logging.getLogger(__name__)


EXAMPLE = ("tfm-workstation run --controller pd --clock sim --duration-s 30 --push linear:0.05:2.0:+1 "
           "--rerun save:runs/pd.rrd")


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser("run", help="live controller: sync, predict, localise, command",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--controller", choices=("open-loop", "pd", "dfpc", "pfc"),
                   help="control law (default: [controller] kind, else dfpc)")
    p.add_argument("--model", type=model_folder, default=None,
                   help="model folder (TFM + CLM + scalers) or shipped name (default, small-tfm); without "
                        "it, the default, or small-tfm when the thesis chain's step cannot keep up "
                        "(docs/fleet.md)")
    p.add_argument("--backend", default="auto", choices=("auto", "eager", "openvino", "onnxruntime"),
                   help="inference backend (default auto: the fastest one built)")
    p.add_argument("--finger-id", default=keys.DEFAULT_FINGER_ID)
    p.add_argument("--robot-id", default=keys.DEFAULT_ROBOT_ID)
    p.add_argument("--fingers", default=None, metavar="IDS",
                   help="a fleet: comma-separated finger ids, one loop each (docs/fleet.md); "
                        "default: the [fleet] table, else --finger-id alone")
    p.add_argument("--robots", default=None, metavar="IDS",
                   help="the robot each of --fingers drives, in the same order (repeat a robot for "
                        "every finger it carries), or one robot for all")
    p.add_argument("--batch-window-ms", type=float, default=None, metavar="MS",
                   help="fleet: how long the first finger's prediction waits for the others' to batch "
                        "them (default a quarter of a 60 Hz frame period, 4.0 ms; 0 = never wait)")
    p.add_argument("--sync", choices=("interpolate", "approximate"),
                   help="frame/pose pairing (default: [sync] policy, else interpolate)")
    p.add_argument("--clock", choices=("wall", "sim"), default="wall",
                   help="wall: map the finger's clock by NTP-style probes; sim: the bridge's sim stamps")
    p.add_argument("--rerun", action="append", default=None, metavar="SPEC",
                   help="spawn | save:FILE | serve[:PORT] | connect:URL | none; repeatable "
                        "(default none)")
    p.add_argument("--duration-s", type=float, default=None,
                   help="stop after this many seconds of wall-clock time (default: until SIGINT/SIGTERM)")
    p.add_argument("--threads", type=int, default=None, help="torch threads for inference")
    add_push_arg(p, "ask the bridge for one reference push once the no-contact reference is captured")
    add_connection_args(p)
    p.set_defaults(func=run, config_tables=("controller", "contact", "sync", "zenoh", "fleet"))


def _request_push(session: Any, robot_id: str, spec: Any) -> None:
    from protocol.messages import PushReply, PushRequest
    from protocol.transport import query

    request = PushRequest(spec=spec, requested_by="tfm-workstation run")
    result = query(session, keys.robot_push(robot_id), request, expect=PushReply, timeout_s=2.0)
    for reply in result.replies:
        if reply.accepted:
            log.info("push %d accepted: %s", reply.push_id, spec)
        else:
            log.warning("push rejected: %s", reply.reason)
    if not result.replies:
        log.warning("no bridge answered the push request on %s %s", keys.robot_push(robot_id),
                    "; ".join(result.errors))


# Steps after the no-contact reference before ``--push`` asks for the push: the bridge's states
# have been arriving for a few frames by then, so the push starts from a synchronised stream.
PUSH_AFTER_REFERENCE_STEPS = 5


def _stack(args: argparse.Namespace) -> tuple[ControlStack, ControlLoop] | int:
    """The control stack for ``args`` (workstation/control/stack.py) and its loop, or an exit
    code after saying why the controller cannot run."""
    from protocol.settings import ConfigError
    from workstation.control.config import load_control_config
    from workstation.control.stack import ModelMissing, folder_gains, load_models, load_stack

    kind = args.controller or load_control_config(args.config)[0].kind
    models = None
    try:
        models = load_models(args.model, args.backend, args.threads)
        bundle = getattr(models.predictor, "bundle", None)  # both predictors keep theirs
        log.info("models from %s (%s, %s), digest %s", models.path, models.backend, models.precision,
                 getattr(bundle, "digest", "") or "none")
    except ModelMissing as exc:
        need = {"dfpc": "d-FPC needs a trained TFM and CLM", "pd": "PD needs a CLM to locate the stem",
                "pfc": "PFC needs a CLM and a turn model"}
        if kind in need:
            print(f"tfm-workstation run: {need[kind]}: {exc}. Train one (tfm-workstation train "
                  f"{'tfm|clm' if kind == 'dfpc' else 'clm'} ... --out DIR) and pass --model DIR.",
                  file=sys.stderr)
            return 2
        log.warning("open loop without a model: %s; stem location s_t will not be reported", exc)
    except (ValueError, RuntimeError) as exc:  # ModelFolderError, InferenceError name the cause
        print(f"tfm-workstation run: cannot load models from {args.model or 'the default folder'}: {exc}",
              file=sys.stderr)
        return 2
    try:
        stack = load_stack(models, args.config, args.controller, model_dir=args.model)
        loop = stack.loop()
    except ConfigError:
        raise
    except ValueError as exc:
        raise ConfigError(f"{args.model or 'the default model folder'}: {exc}") from None
    gains = folder_gains(models.path if models is not None else args.model)
    log.info("gains: %s%s", gains or "defaults (the model folder ships none)",
             f", {args.config} laid over them" if args.config else "")
    if stack.controller.kind == "dfpc":
        log.info("d-FPC: s_hat from %s, %s derivative", stack.controller.dfpc_s_hat,
                 stack.controller.dfpc_derivative)
    if stack.models is not None:
        _warm(stack)
        from workstation.live.fleet import pick_for_frame_rate

        picked = pick_for_frame_rate(stack, lambda: _smaller_tfm(args), getattr(args, "fleet_size", 1),
                                     may_switch=args.model is None)
        if picked is not stack:
            stack, loop = picked, picked.loop()
    return stack, loop


def _warm(stack: ControlStack) -> None:
    assert stack.models is not None
    t0, graphs = time.monotonic(), stack.graphs()
    stack.models.predictor.warm_up(graphs)  # before the first frame, not at first contact
    log.info("graphs %s ready in %.1f s", ", ".join(graphs), time.monotonic() - t0)


def _smaller_tfm(args: argparse.Namespace) -> ControlStack | None:
    """The shipped smaller TFM's stack (its own gains, ``--config`` laid over them), warm; None
    when it cannot be loaded (the reason logged)."""
    from workstation.control.stack import load_models, load_stack
    from workstation.models import SMALL_TFM_DIR

    try:
        models = load_models(SMALL_TFM_DIR, args.backend, args.threads)
        stack = load_stack(models, args.config, args.controller, model_dir=SMALL_TFM_DIR)
    except (ValueError, RuntimeError, OSError) as exc:
        log.warning("the smaller TFM (%s) cannot be used: %s", SMALL_TFM_DIR, exc)
        return None
    _warm(stack)
    return stack


def run(args: argparse.Namespace) -> int:
    from protocol.settings import ConfigError, load_section
    from protocol.transport import settings_from_args
    from workstation.fleet import resolve_fleet
    from workstation.sync import SyncConfig
    from workstation.viz.rerun_log import RerunSpec

    if args.duration_s is not None and not args.duration_s > 0:
        raise ConfigError(f"--duration-s must be > 0, got {args.duration_s}")
    try:
        keys.finger_frame(args.finger_id)
        keys.robot_cmd(args.robot_id)
        specs = [RerunSpec.parse(s) for s in (args.rerun or ["none"])]
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    fleet = resolve_fleet(args.fingers, args.robots, args.finger_id, args.robot_id, args.config)
    if len(fleet.pairs) == 1:
        args.finger_id, args.robot_id = fleet.pairs[0]
    elif any(spec.kind not in ("none", "save") for spec in specs):
        raise ConfigError("a fleet logs to Rerun with --rerun save:FILE only (one FILE-<finger>.rrd each)")
    args.fleet_size = len(fleet.pairs)
    window_ms = 4.0 if args.batch_window_ms is None else args.batch_window_ms
    if not 0.0 <= window_ms < 1000.0:
        raise ConfigError(f"--batch-window-ms must be in [0, 1000), got {window_ms}")
    sync_cfg = load_section(SyncConfig, args.config, "sync")
    if args.sync:
        sync_cfg = replace(sync_cfg, policy=args.sync)
    zenoh_settings = settings_from_args(args)
    stop = threading.Event()

    def _on_signal(signum: int, _frame: Any) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    # Before the models load: a SIGTERM during a long warm-up ends the run with exit 0 too.
    previous = {sig: signal.signal(sig, _on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        built = _stack(args)
        if isinstance(built, int):
            return built
        if stop.is_set():
            return 0
        stack, loop = built
        if len(fleet.pairs) == 1:
            frames = _serve(args, stack, loop, sync_cfg, zenoh_settings, specs, stop)
        else:
            from workstation.live.fleet import FleetRun

            # A fleet ends 0 even when a finger sent nothing: its own log says which did.
            FleetRun(fleet, stack, sync_cfg, specs, window_ms * 1e-3, args).serve(zenoh_settings, stop)
            frames = -1
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if frames == 0:
        print(f"tfm-workstation run: no frame arrived on {keys.finger_frame(args.finger_id)}: nothing was "
              f"controlled. Is the finger up (finger-edge status) and on the same Zenoh network "
              f"(--connect)?", file=sys.stderr)
        return NO_FRAMES_EXIT
    return 0


NO_FRAMES_EXIT = 3  # the run ended without a single frame (not a configuration error, which is 2)
SILENCE_WARN_S = 5.0  # with no frame for this long, the log says so (and again every as long)


def _serve(args: argparse.Namespace, stack: Any, loop: Any, sync_cfg: Any, zenoh_settings: Any,
           specs: list[Any], stop: threading.Event) -> int:
    """The live controller until ``stop``, ``--duration-s`` or a signal; the summary logged.
    Returns the number of frames received."""
    from protocol.transport import open_session
    from workstation.live.memory import MemoryKeeper
    from workstation.live.runner import LiveController
    from workstation.viz.rerun_log import RerunLogger

    kind = stack.controller.kind
    viz = RerunLogger(specs, finger_id=args.finger_id, horizon=stack.loop_config.horizon)
    # Start-up is over (models loaded, graphs warm): what is alive now stays, so it leaves the
    # garbage collector's walks, and the heap is trimmed from now on (issue 16, finding 9).
    memory = MemoryKeeper()
    memory.start()
    try:
        with open_session(zenoh_settings) as session:
            live = LiveController(session, loop, finger_id=args.finger_id, robot_id=args.robot_id,
                                  sync_config=sync_cfg, clock=args.clock, viz=viz, controller_name=kind)
            live.start()
            log.info("running %s on %s -> %s (sync %s, clock %s)", kind,
                     keys.finger_frame(args.finger_id), keys.robot_cmd(args.robot_id),
                     sync_cfg.policy, args.clock)
            try:
                _wait(args, session, live, stack.contact.reference_frames, stop)
            finally:
                live.stop()
            st = live.stats
            log.info("done: %d frames, %d steps, %d skipped, %d lapsed, %d decode errors, "
                     "%d bad messages, %d commands, compute p50 %.2f ms", st.frames, st.steps,
                     st.skipped, st.lapsed, st.decode_errors, live.bad_messages, st.commands,
                     st.compute_ms.percentile(50))
            _warn_if_invalid(kind, st)
            for guard in (live.frame_guard, live.state_guard):
                g = guard.stats
                log.info("refused on %s: %d wrong id, %d stamped ahead, %d seq backward; "
                         "%d restarts taken back", guard.key, g.wrong_id, g.ahead, g.backward,
                         g.restarts)
            if args.clock == "wall":
                cs = live.clock.stats
                log.info("clock: %d replies used, %d rejected, %d outliers, %d steps; frames dropped "
                         "for the clock: %d without an offset, %d implausible, %d latency jumps "
                         "(%d of them a slower network: the latency floor restarted)",
                         cs.samples, cs.rejected, cs.outliers, cs.steps, cs.no_offset, cs.implausible,
                         cs.latency_jumps, cs.latency_changes)
            return live.frames_received
    finally:
        memory.stop()
        log.info("memory: %s", memory.summary())
        viz.close()


def _wait(args: argparse.Namespace, session: Any, live: Any, reference_frames: int,
          stop: threading.Event) -> None:
    """Until stopped or the duration is up; ``--push`` once the no-contact reference is in and
    the bridge's states are arriving."""
    deadline = None if args.duration_s is None else time.monotonic() + args.duration_s
    push_pending = args.push is not None
    silence = _Silence(live, args.finger_id, args.robot_id)
    while not stop.is_set():
        silence.check()
        if push_pending and live.loop.contact.reference is not None \
                and live.stats.steps > reference_frames + PUSH_AFTER_REFERENCE_STEPS:
            _request_push(session, args.robot_id, args.push)
            push_pending = False
        remaining = 0.5 if deadline is None else deadline - time.monotonic()
        if remaining <= 0:
            break
        stop.wait(min(0.1 if push_pending else 0.5, remaining))


# More than this share of the frames skipped because the step was slower than the frames came:
# the figures of such a run say more about the machine's load than about the controller.
FELL_BEHIND_SHARE = 0.25


def _warn_if_invalid(kind: str, st: Any) -> None:
    """The two ways a run can look fine and not be: it never saw contact, or it fell behind."""
    seen = st.steps + st.skipped
    if kind in ("pd", "dfpc") and st.steps > 0 and st.contact_steps == 0:
        log.warning("%s never detected contact in %d steps: it commanded zero throughout (was the stem "
                    "touched? on a loaded machine the contact tracker can miss a short push; on a quiet one, "
                    "the contact may be too faint for [contact] on_score)", kind, st.steps)
    if seen and st.skipped > FELL_BEHIND_SHARE * seen:
        log.warning("the controller fell behind: %d of %d frames skipped (compute p50 %.1f ms, a frame "
                    "every 16.7 ms at 60 Hz); its figures reflect the machine's load", st.skipped, seen,
                    st.compute_ms.percentile(50))


class _Silence:
    """Says, every ``SILENCE_WARN_S``, that no frame (or no robot state) has arrived yet:
    a controller waiting on a finger that is not up must not look like one that runs."""

    def __init__(self, live: Any, finger_id: str, robot_id: str) -> None:
        self.live, self.finger_id, self.robot_id = live, finger_id, robot_id
        self._since = self._said = time.monotonic()

    def check(self) -> None:
        now = time.monotonic()
        frames = self.live.frames_received
        if frames or now - self._said < SILENCE_WARN_S:
            return
        self._said = now
        finger = "up" if self.live.alive("finger") else "not seen (no liveliness token)"
        bridge = "up" if self.live.alive("bridge") else "not seen"
        log.warning("no frame on %s for %.0f s: finger %s %s, bridge %s %s. Start `finger-edge run` "
                    "(and a bridge) or check --connect; `finger-edge status` lists the fingers it reaches",
                    keys.finger_frame(self.finger_id), now - self._since, self.finger_id, finger,
                    self.robot_id, bridge)
