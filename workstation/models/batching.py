"""One predictor for a fleet: every finger's step in one batched call when their frames coincide.

Each finger's controller loop runs on its own inference thread and gets a
:class:`FleetClient` (the :class:`workstation.control.stack.ModelPredictor` the loop already
knows). A call (``locate``, ``drift`` or ``step``) becomes a request; the first request of a
round waits up to ``window_s`` (a fraction of a frame period) for the other *active* fingers'
requests of the same kind, then runs them all as one batched call of the exported graph
(``ExportedPredictor.locate_batch`` / ``drift_batch`` / ``step_batch``). A round of one is the
ordinary single call. A finger is active while it asked within the last ``active_s``, or within
``ACTIVE_PERIODS`` of its own interval between asks when that is longer (a step slower than
``active_s``, the thesis chain's on a CPU, would otherwise leave every finger out of every
round, and rounds of one stay slow enough to keep it so). A finger that stalls or dies drops
out of the count after that, so the others wait for it at most one window a round, and never
once it has gone (the window bounds the wait in any case).

The batched graphs compute, per finger, the same function as the single ones (tested), so
batching changes the cost, not the result. Calls into the compiled graphs are serialised by
one lock: an OpenVINO infer request and onnxruntime's session are each used by one thread at
a time, whichever finger's thread leads the round.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

F32 = npt.NDArray[np.float32]
KINDS = ("locate", "drift", "step")
RING = 4096  # recent rounds kept for the batch-size and wait figures
ACTIVE_PERIODS = 1.5  # ... or while it asked within this many of its own last ask intervals
MAX_INTERVAL_S = 1.0  # an interval counts up to this: a finger back from a long stall is not
#                       waited for long after it stalls again


@dataclass
class _Request:
    client: int
    args: tuple[Any, ...]
    done: threading.Event = field(default_factory=threading.Event)
    result: Any = None
    error: BaseException | None = None


@dataclass
class BatchStats:
    """Rounds run, by batch size, and how long the leader of each round waited (ms)."""

    sizes: list[int] = field(default_factory=list)
    waits_ms: list[float] = field(default_factory=list)
    calls_ms: list[float] = field(default_factory=list)
    kinds: list[str] = field(default_factory=list)

    def add(self, kind: str, size: int, wait_ms: float, call_ms: float) -> None:
        self.sizes.append(size)
        self.waits_ms.append(wait_ms)
        self.calls_ms.append(call_ms)
        self.kinds.append(kind)
        if len(self.sizes) > RING:
            for ring in (self.sizes, self.waits_ms, self.calls_ms, self.kinds):
                del ring[:len(ring) - RING]

    def summary(self) -> dict[str, Any]:
        if not self.sizes:
            return {"rounds": 0}
        sizes, waits = np.asarray(self.sizes), np.asarray(self.waits_ms)
        return {"rounds": int(sizes.size), "batch_mean": round(float(sizes.mean()), 3),
                "batch_max": int(sizes.max()),
                "batched_share": round(float((sizes > 1).mean()), 3),
                "wait_ms_p50": round(float(np.percentile(waits, 50)), 3),
                "wait_ms_p99": round(float(np.percentile(waits, 99)), 3)}


class BatchedPredictor:
    """Serves many :class:`FleetClient` s from one exported predictor (see the module doc).

    ``predictor`` needs ``locate``/``drift``/``step`` and, for batching, ``locate_batch``,
    ``drift_batch``, ``step_batch`` and ``sibling()`` (``ExportedPredictor`` and
    ``DevicePredictor`` have them); without the batch methods every round is a single call.
    """

    def __init__(self, predictor: Any, window_s: float = 0.004, active_s: float = 0.05,
                 max_batch: int = 16, clock: Callable[[], float] = time.monotonic) -> None:
        if not (0.0 <= window_s < float("inf") and active_s > 0 and max_batch >= 1):
            raise ValueError("window_s must be finite and >= 0, active_s > 0, max_batch >= 1")
        self.predictor = predictor
        self.backend: str = predictor.backend
        self.precision: str = predictor.precision
        self.threads: int = getattr(predictor, "threads", 1)
        self.window_s, self.active_s, self.max_batch = window_s, active_s, max_batch
        self.stats = BatchStats()
        self._clock = clock
        self._cond = threading.Condition()
        self._compute = threading.Lock()
        self._pending: dict[str, list[_Request]] = {k: [] for k in KINDS}
        self._leading = dict.fromkeys(KINDS, False)
        self._last_ask: dict[str, dict[int, float]] = {k: {} for k in KINDS}
        self._interval: dict[str, dict[int, float]] = {k: {} for k in KINDS}  # between its last two asks
        self._clients: list[FleetClient] = []
        self.batching = all(hasattr(predictor, f"{k}_batch") for k in KINDS)

    def client(self) -> FleetClient:
        """A predictor handle for one finger's loop (its own context-encoding cache)."""
        own = self.predictor.sibling() if hasattr(self.predictor, "sibling") else self.predictor
        c = FleetClient(self, len(self._clients), own)
        self._clients.append(c)
        return c

    def warm_up(self, graphs: Sequence[str] | None = None) -> None:
        with self._compute:
            self.predictor.warm_up(graphs)
            if self.batching and hasattr(self.predictor, "warm_up_batched"):
                self.predictor.warm_up_batched(graphs)

    def _expected(self, kind: str, now: float) -> int:
        asked, every = self._last_ask[kind], self._interval[kind]
        return max(1, sum(1 for c, t in asked.items()
                          if now - t <= max(self.active_s, ACTIVE_PERIODS * every.get(c, 0.0))))

    def submit(self, kind: str, client: int, args: tuple[Any, ...]) -> Any:
        """Run one request, batched with whatever coincides with it; returns its result."""
        req = _Request(client, args)
        with self._cond:
            now = self._clock()
            expected = self._expected(kind, now)  # before this ask: a newcomer does not hold others
            previous = self._last_ask[kind].get(client)
            if previous is not None:
                self._interval[kind][client] = min(now - previous, MAX_INTERVAL_S)
            self._last_ask[kind][client] = now
            self._pending[kind].append(req)
            lead = not self._leading[kind]
            if lead:
                self._leading[kind] = True
            self._cond.notify_all()
        if lead:
            self._lead(kind, max(expected, 1))
        req.done.wait()
        if req.error is not None:
            raise req.error
        return req.result

    def _lead(self, kind: str, expected: int) -> None:
        t0 = self._clock()
        deadline = t0 + (self.window_s if self.batching else 0.0)
        with self._cond:
            while len(self._pending[kind]) < min(expected, self.max_batch):
                left = deadline - self._clock()
                if left <= 0:
                    break
                self._cond.wait(left)
        with self._compute:
            with self._cond:  # take the round; a request from now on leads the next one
                batch = self._pending[kind][:self.max_batch]
                del self._pending[kind][:len(batch)]
                rest = bool(self._pending[kind])
                self._leading[kind] = rest  # overflow beyond max_batch: led by this thread below
            waited = (self._clock() - t0) * 1e3
            t1 = time.perf_counter()
            self._run(kind, batch)
            self.stats.add(kind, len(batch), waited, (time.perf_counter() - t1) * 1e3)
        if rest:
            self._lead(kind, 0)

    def _run(self, kind: str, batch: list[_Request]) -> None:
        try:
            if len(batch) == 1 or not self.batching:
                results = [getattr(self._clients[r.client].own, kind)(*r.args) for r in batch]
            elif kind == "step":
                caches = [self._clients[r.client].own for r in batch]
                results = self.predictor.step_batch([r.args for r in batch], caches)
            else:
                results = getattr(self.predictor, f"{kind}_batch")([r.args for r in batch])
            for r, out in zip(batch, results, strict=True):
                r.result = out
        except BaseException as exc:  # every waiter hears it, not only the leader
            for r in batch:
                r.error = exc
        finally:
            for r in batch:
                r.done.set()


class FleetClient:
    """One finger's view of the :class:`BatchedPredictor`: the predictor interface the control
    stack uses (``locate``, ``step``, ``drift``, ``warm_up``)."""

    def __init__(self, server: BatchedPredictor, index: int, own: Any) -> None:
        self.server, self.index, self.own = server, index, own
        self.backend, self.precision, self.threads = server.backend, server.precision, server.threads
        self.bundle = getattr(own, "bundle", None)

    def locate(self, frames: F32, reference: F32) -> F32:
        return self.server.submit("locate", self.index, (frames, reference))

    def drift(self, frames: F32, reference: F32) -> F32:
        return self.server.submit("drift", self.index, (frames, reference))

    def step(self, frames: F32, poses: F32, reference: F32) -> Any:
        return self.server.submit("step", self.index, (frames, poses, reference))

    def warm_up(self, graphs: Sequence[str] | None = None) -> None:
        self.server.warm_up(graphs)
