"""Batched prediction for a fleet: the batched graphs give each finger what its single call gives,
and the batcher runs coinciding requests as one round and never waits for a finger that left."""

from __future__ import annotations

import threading
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.waiting import wait_until
from workstation.models.batching import BatchedPredictor, FleetClient
from workstation.models.clm import CLMConfig
from workstation.models.drift import DriftConfig, DriftHead
from workstation.models.folder import ModelBundle, random_bundle
from workstation.models.inference import ExportedPredictor, make_predictor
from workstation.models.tfm import TFMConfig

C, H, SIZE = 3, 4, 32


@pytest.fixture(scope="module")
def bundle() -> ModelBundle:
    """The predictor's code at a small size (exports in seconds), with a drift head."""
    torch.manual_seed(3)
    tcfg = TFMConfig(context=C, horizon=H, image_size=SIZE, enc_channels=(16, 32), dec_channels=16,
                     output="thesis")
    small = random_bundle(seed=5, tfm_config=tcfg, clm_config=CLMConfig(image_size=SIZE))
    return replace(small, drift=DriftHead(DriftConfig(context=C, horizon=H, image_size=SIZE)).eval())


@pytest.fixture(scope="module")
def predictor(bundle: ModelBundle, tmp_path_factory: pytest.TempPathFactory) -> ExportedPredictor:
    p = make_predictor(bundle, "onnxruntime", threads=1, cache_dir=tmp_path_factory.mktemp("onnx"))
    assert isinstance(p, ExportedPredictor)
    p.warm_up(["clm", "drift", "encoder", "step"])
    p.warm_up_batched(["drift", "step"])
    return p


def _windows(n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [(rng.random((C, 3, SIZE, SIZE), dtype=np.float32),
             rng.uniform(-1, 1, (C + H, 6)).astype(np.float32),
             rng.random((3, SIZE, SIZE), dtype=np.float32)) for _ in range(n)]


def test_batched_graphs_compute_each_window_as_the_single_call(predictor: ExportedPredictor) -> None:
    windows = _windows(4, 0)
    singles = [predictor.sibling() for _ in windows]
    owners = [predictor.sibling() for _ in windows]
    drift = predictor.drift_batch([(f, r) for f, _, r in windows])
    located = predictor.locate_batch([(f, r) for f, _, r in windows])
    steps = predictor.step_batch(windows, owners)
    for i, (f, p, r) in enumerate(windows):
        np.testing.assert_allclose(drift[i], predictor.drift(f, r), atol=1e-5)
        np.testing.assert_allclose(located[i], predictor.locate(f, r), atol=1e-6)
        one = singles[i].step(f, p, r)
        np.testing.assert_allclose(steps[i].pred, one.pred, atol=1e-5)
        np.testing.assert_allclose(steps[i].s_pred, one.s_pred, atol=1e-5)
        assert abs(steps[i].s_now - one.s_now) < 1e-5
    # The next window of each finger (one new frame) hits the owner's cache for the older frames.
    rng = np.random.default_rng(9)
    nxt = [(np.concatenate([f[1:], rng.random((1, 3, SIZE, SIZE), dtype=np.float32)]), p, r)
           for f, p, r in windows]
    hits = [o.cache.hits for o in owners]
    again = predictor.step_batch(nxt, owners)
    assert all(o.cache.hits - h == C - 1 for o, h in zip(owners, hits, strict=True))
    for i, (f, p, r) in enumerate(nxt):
        np.testing.assert_allclose(again[i].s_pred, singles[i].step(f, p, r).s_pred, atol=1e-5)


def test_coinciding_requests_run_as_one_round(predictor: ExportedPredictor) -> None:
    server = BatchedPredictor(predictor, window_s=5.0, active_s=30.0)
    clients = [server.client() for _ in range(3)]
    windows = _windows(3, 1)
    out: list[np.ndarray | None] = [None] * 3
    rounds = 4

    def finger(i: int, barrier: threading.Barrier) -> None:
        for _ in range(rounds):
            barrier.wait(timeout=30)
            out[i] = clients[i].drift(windows[i][0], windows[i][2])

    barrier = threading.Barrier(3)
    threads = [threading.Thread(target=finger, args=(i, barrier)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not any(t.is_alive() for t in threads)
    for i in range(3):
        np.testing.assert_allclose(out[i], predictor.drift(windows[i][0], windows[i][2]), atol=1e-5)
    # The first round cannot know who else will ask; once all three have asked, every round is
    # all three (the window is far longer than any lag between the barrier's threads).
    assert server.stats.sizes[-1] == 3 and max(server.stats.sizes) == 3
    assert sum(server.stats.sizes) == 3 * rounds
    summary = server.stats.summary()
    assert summary["batch_max"] == 3 and summary["rounds"] == len(server.stats.sizes)


class _MovedClock:
    """A clock the test moves, so "active" is decided without sleeping."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._now = 0.0

    def __call__(self) -> float:
        with self._lock:
            return self._now

    def at(self, t: float) -> None:
        with self._lock:
            self._now = t


def _round_of_two(server: BatchedPredictor, a: FleetClient, b: FleetClient,
                  wa: tuple[np.ndarray, np.ndarray], wb: tuple[np.ndarray, np.ndarray]) -> None:
    """b asks first and waits for a (both active); a asks: one round of the two."""
    done = threading.Event()
    threading.Thread(target=lambda: (b.drift(*wb), done.set()), daemon=True).start()
    wait_until(lambda: bool(server._pending["drift"]), 10, "b's request")
    a.drift(*wa)
    wait_until(done.is_set, 10, "the round of a and b")
    assert server.stats.sizes[-1] == 2


def test_a_finger_that_stops_asking_holds_nobody(predictor: ExportedPredictor) -> None:
    clock = _MovedClock()
    window_s = 3600.0  # a round that waited for the window would never end within the test
    server = BatchedPredictor(predictor, window_s=window_s, active_s=0.5, clock=clock)
    a, b = server.client(), server.client()
    (fa, _, ra), (fb, _, rb) = _windows(2, 2)
    a.drift(fa, ra)  # alone: nobody else was active
    b.drift(fb, rb)  # a newcomer waits for nobody either (a is active, but b counted itself out)
    assert server.stats.sizes == [1, 1]
    clock.at(0.1)
    # Both active now: b waits for a (asked 0.1 s ago), and a asks: one round of two.
    _round_of_two(server, a, b, (fa, ra), (fb, rb))
    clock.at(5.0)  # a (a finger that died) has not asked for 4.9 s: no longer active
    result = b.drift(fb, rb)  # with a window of an hour, this returns only if it does not wait
    np.testing.assert_allclose(result, predictor.drift(fb, rb), atol=1e-5)
    assert server.stats.sizes[-1] == 1


def test_fingers_whose_steps_outlast_active_s_still_batch_and_a_dead_one_still_drops_out(
        predictor: ExportedPredictor) -> None:
    """Rounds 0.12 s apart (a thesis-chain step on a CPU) against ``active_s`` 0.05 s: each finger
    counts as active by its own interval between asks. With ``active_s`` alone every round was a
    round of one (measured: batch mean 1.03 for two fingers of the smaller TFM's chain)."""
    clock = _MovedClock()
    server = BatchedPredictor(predictor, window_s=3600.0, active_s=0.05, clock=clock)
    a, b = server.client(), server.client()
    (fa, _, ra), (fb, _, rb) = _windows(2, 4)
    for t in (0.0, 0.12):  # the first two asks: no interval known yet, nobody waits
        clock.at(t)
        a.drift(fa, ra)
        b.drift(fb, rb)
    assert server.stats.sizes == [1, 1, 1, 1]
    clock.at(0.24)  # a asked 0.12 s ago, longer than active_s but within 1.5 of its own interval
    _round_of_two(server, a, b, (fa, ra), (fb, rb))
    clock.at(10.0)  # a died: 9.76 s since its last ask, far beyond 1.5 x 0.12 s
    np.testing.assert_allclose(b.drift(fb, rb), predictor.drift(fb, rb), atol=1e-5)
    assert server.stats.sizes[-1] == 1


def test_an_error_reaches_every_waiter_and_the_next_round_runs(predictor: ExportedPredictor,
                                                               tmp_path: Path) -> None:
    server = BatchedPredictor(predictor, window_s=0.0)
    client = server.client()
    f, _, r = _windows(1, 3)[0]
    with pytest.raises(Exception, match="frames must be"):
        client.drift(f[:1], r)
    np.testing.assert_allclose(client.drift(f, r), predictor.drift(f, r), atol=1e-5)


def test_the_device_predictor_matches_eager_and_batches(bundle: ModelBundle) -> None:
    """The GPU path's code, run on the CPU (no GPU here): the same values as the eager reference,
    batched or not; on a CUDA machine ``make_predictor(..., "auto")`` picks it."""
    from workstation.models.device import DevicePredictor
    from workstation.models.inference import EagerPredictor

    device = DevicePredictor(bundle, "cpu", "f32", threads=1)
    eager = EagerPredictor(bundle, threads=1)
    windows = _windows(3, 7)
    batched = device.step_batch(windows, [device] * 3)
    drifts = device.drift_batch([(f, r) for f, _, r in windows])
    for (f, p, r), got, d in zip(windows, batched, drifts, strict=True):
        want = eager.step(f, p, r)
        np.testing.assert_allclose(got.pred, want.pred, atol=1e-5)
        np.testing.assert_allclose(got.s_pred, want.s_pred, atol=1e-5)
        np.testing.assert_allclose(d, eager.drift(f, r), atol=1e-6)
        np.testing.assert_allclose(device.locate(f, r), eager.locate(f, r), atol=1e-6)
        np.testing.assert_allclose(device.predict(f, p), want.pred, atol=1e-5)
    server = BatchedPredictor(device, window_s=0.0)
    np.testing.assert_allclose(server.client().drift(windows[0][0], windows[0][2]), drifts[0], atol=1e-6)


def test_a_denoise_tfm_batches_as_its_single_call(tmp_path: Path) -> None:
    """The denoise stage's rollout graphs take one more input (the context mean): the batched
    graph gets each window's own, and gives what the single call gives."""
    torch.manual_seed(4)
    tcfg = TFMConfig(context=C, horizon=H, image_size=SIZE, enc_channels=(16, 32), dec_channels=16,
                     output="denoise")
    b = random_bundle(seed=6, tfm_config=tcfg, clm_config=CLMConfig(image_size=SIZE))
    with torch.no_grad():
        torch.nn.init.normal_(b.tfm.warp.weight, std=0.05)
    p = make_predictor(b, "onnxruntime", threads=1, cache_dir=tmp_path)
    assert isinstance(p, ExportedPredictor)
    windows = _windows(3, 2)
    steps = p.step_batch(windows, [p.sibling() for _ in windows])
    for i, (f, q, r) in enumerate(windows):
        one = p.sibling().step(f, q, r)
        assert np.mean(np.abs(steps[i].pred - one.pred) > 1e-4) < 1e-3  # the 8-bit grid's edges
        np.testing.assert_allclose(steps[i].s_pred, one.s_pred, atol=1e-3)
