"""The two sync policies: hand-computed cases and property tests."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.clock import ClockSample
from protocol.messages import RobotState
from workstation.geometry import quat_from_axis_angle, quat_to_euler_zyx
from workstation.sync import (
    ApproximateFrameSync,
    ApproximateTimeSynchronizer,
    ClockMapper,
    InterpolatingSync,
    Stamped,
    SyncConfig,
    SyncedFrame,
)


def state(stamp_ns: int, x: float = 0.0, yaw: float = 0.0, seq: int = 0) -> RobotState:
    q = quat_from_axis_angle((0, 0, 1), yaw)
    return RobotState(robot_id="panda0", seq=seq, stamp_wall_ns=stamp_ns, stamp_mono_ns=stamp_ns,
                      position_m=(x, 0.0, 0.0), orientation_xyzw=tuple(float(v) for v in q),
                      euler_zyx_rad=(yaw, 0.0, 0.0), linear_velocity_m_s=(0.0, 0.0, 0.0),
                      angular_velocity_rad_s=(0.0, 0.0, 0.0), push_id=0, push_phase="idle",
                      push_t_s=0.0, push=None, yaw_rate_rad_s=0.0)


class Recorder:
    def __init__(self) -> None:
        self.sets: list[tuple[Stamped[str], ...]] = []

    def __call__(self, s: tuple[Stamped[str], ...]) -> None:
        self.sets.append(s)

    def names(self) -> list[tuple[str, ...]]:
        return [tuple(m.item for m in s) for s in self.sets]


def feed(sync: ApproximateTimeSynchronizer[str], events: list[tuple[int, int, str]]) -> None:
    for topic, t, name in events:
        sync.add(topic, t, name)


# -- approximate: hand-computed ---------------------------------------------------------

def test_approximate_picks_the_nearest_state_once_proven() -> None:
    rec = Recorder()
    sync = ApproximateTimeSynchronizer(2, rec, queue_size=10)
    feed(sync, [(1, 90, "s90"), (1, 99, "s99"), (0, 100, "f100")])
    assert rec.sets == []  # a state at 100..100.9 could still beat s99: not proven yet
    feed(sync, [(1, 103, "s103")])
    assert rec.names() == [("f100", "s99")]
    assert sync.queued() == 1  # s103 waits for the next frame


def test_approximate_prefers_a_later_state_only_beyond_the_age_penalty() -> None:
    rec = Recorder()
    sync = ApproximateTimeSynchronizer(2, rec, queue_size=10)
    # 100.5 is 0.5 from the frame, s99 is 1.0: (100.5-100)*1.1 < 1 -> the later one wins
    feed(sync, [(1, 990, "s99"), (0, 1000, "f100"), (1, 1005, "s100.5")])
    assert rec.names() == [("f100", "s100.5")]
    rec2 = Recorder()
    sync2 = ApproximateTimeSynchronizer(2, rec2, queue_size=10)
    # 100.95 is closer (0.95 < 1.0) but 0.95*1.1 >= 1: the age penalty keeps s99
    feed(sync2, [(1, 9900, "s99"), (0, 10000, "f100"), (1, 10095, "s100.95")])
    assert rec2.names() == [("f100", "s99")]


def test_approximate_virtual_heads_publish_without_waiting() -> None:
    rec = Recorder()
    # states at least 2 apart: nothing after s99 can come before 101, so s99 is proven
    sync = ApproximateTimeSynchronizer(2, rec, queue_size=10, inter_message_lower_bounds_ns=(0, 2))
    feed(sync, [(1, 99, "s99"), (0, 100, "f100")])
    assert rec.names() == [("f100", "s99")]


def test_approximate_max_interval_drops_a_too_distant_state() -> None:
    rec = Recorder()
    sync = ApproximateTimeSynchronizer(2, rec, queue_size=10, max_interval_ns=10)
    feed(sync, [(1, 50, "s50"), (0, 100, "f100")])
    assert rec.sets == [] and sync.dropped[1] == 1
    feed(sync, [(1, 101, "s101")])
    assert rec.sets == []  # a frame at 101 could still pair exactly with s101
    feed(sync, [(0, 110, "f110")])
    assert rec.names() == [("f100", "s101")]


def test_approximate_queue_one_drops_the_oldest() -> None:
    rec = Recorder()
    sync = ApproximateTimeSynchronizer(2, rec, queue_size=1)
    feed(sync, [(1, 90, "s90"), (1, 95, "s95")])
    assert sync.dropped[1] == 1 and sync.queued() == 1
    feed(sync, [(0, 100, "f100"), (1, 101, "s101")])
    assert rec.names() == [("f100", "s101")]


def test_approximate_three_topics_minimise_the_spread() -> None:
    rec = Recorder()
    sync = ApproximateTimeSynchronizer(3, rec, queue_size=10)
    feed(sync, [(0, 0, "a0"), (1, 8, "b8"), (2, 9, "c9"), (0, 10, "a10"), (1, 20, "b20"),
                (2, 21, "c21"), (0, 30, "a30")])
    # {a10, b8, c9} spans 2; {a0, b8, c9} spans 9
    assert rec.names()[0] == ("a10", "b8", "c9")


def test_approximate_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="at least 2"):
        ApproximateTimeSynchronizer(1, Recorder())
    with pytest.raises(ValueError, match="queue_size"):
        ApproximateTimeSynchronizer(2, Recorder(), queue_size=0)
    sync = ApproximateTimeSynchronizer(2, Recorder())
    with pytest.raises(ValueError, match="topic"):
        sync.add(2, 0, "x")


# -- approximate: properties ------------------------------------------------------------

@st.composite
def streams(draw: st.DrawFn) -> tuple[int, list[tuple[int, int, str]]]:
    n = draw(st.integers(2, 3))
    events: list[tuple[int, int, str]] = []
    for topic in range(n):
        gaps = draw(st.lists(st.integers(1, 50), min_size=1, max_size=30))
        t = draw(st.integers(0, 20))
        for i, g in enumerate(gaps):
            t += g
            events.append((topic, t, f"{topic}:{i}"))
    jitter = draw(st.lists(st.integers(0, 5), min_size=len(events), max_size=len(events)))
    order = sorted(range(len(events)), key=lambda k: (events[k][1] + jitter[k], k))
    # Arrival order may differ from stamp order across topics, never within one topic.
    arrivals = sorted(order, key=lambda k: (events[k][1] + jitter[k], events[k][0]))
    by_topic: dict[int, list[int]] = {}
    for k in arrivals:
        by_topic.setdefault(events[k][0], []).append(k)
    fixed = []
    cursor = {tp: 0 for tp in by_topic}
    for k in arrivals:
        tp = events[k][0]
        fixed.append(events[sorted(by_topic[tp], key=lambda j: events[j][1])[cursor[tp]]])
        cursor[tp] += 1
    return n, fixed


@settings(max_examples=150, deadline=None)
@given(streams(), st.integers(1, 5), st.integers(1, 60), st.floats(0.0, 0.5))
def test_approximate_properties(stream: tuple[int, list[tuple[int, int, str]]], queue: int,
                                max_interval: int, penalty: float) -> None:
    n, events = stream
    rec = Recorder()
    sync = ApproximateTimeSynchronizer(n, rec, queue_size=queue, max_interval_ns=max_interval,
                                       age_penalty=penalty)
    for topic, t, name in events:
        sync.add(topic, t, name)
        assert sync.queued() <= n * (queue + 1)  # bounded memory
    used: set[str] = set()
    last = [-1] * n
    for s in rec.sets:
        times = [m.time_ns for m in s]
        assert max(times) - min(times) <= max_interval  # never further apart than the bound
        for topic, m in enumerate(s):
            assert m.item.startswith(f"{topic}:")
            assert m.item not in used  # each message in one set at most
            used.add(m.item)
            assert m.time_ns > last[topic]  # output in time order on every topic
            last[topic] = m.time_ns


# -- interpolate: hand-computed ----------------------------------------------------------

def test_interpolate_position_linear_orientation_slerp() -> None:
    out: list[SyncedFrame[str]] = []
    sync: InterpolatingSync[str] = InterpolatingSync(SyncConfig(), out.append,
                                                     clock=ClockMapper(identity=True))
    sync.add_state(state(0, x=0.0, yaw=0.0))
    sync.add_frame("f", capture_remote_ns=2_500_000, arrival_ns=2_600_000)
    assert out == []  # no state after the exposure yet
    sync.add_state(state(10_000_000, x=1.0, yaw=math.pi / 2))
    assert len(out) == 1 and out[0].pose is not None
    pose = out[0].pose
    assert pose.position_m == pytest.approx([0.25, 0.0, 0.0])
    assert quat_to_euler_zyx(pose.orientation_xyzw)[0] == pytest.approx(math.pi / 8)
    assert pose.pose6[3] == pytest.approx(math.pi / 8)
    assert pose.gap_ns == 7_500_000


def test_interpolate_maps_the_finger_clock() -> None:
    clock = ClockMapper()
    # offset = ((6000-1000) + (6010-1030)) / 2 = 4990 ns; bound = ((1030-1000) - 10) / 2 = 10 ns
    est = clock.add(ClockSample(1000, 6000, 6010, 1030))
    assert est.offset_ns == 4990 and est.error_bound_ns == 10
    out: list[SyncedFrame[str]] = []
    sync: InterpolatingSync[str] = InterpolatingSync(SyncConfig(), out.append, clock=clock)
    sync.add_state(state(1_000_000, x=0.0))
    sync.add_state(state(3_000_000, x=2.0))
    sync.add_frame("f", capture_remote_ns=2_000_000 + 4990, arrival_ns=3_000_000)
    assert out[0].capture_local_ns == 2_000_000
    assert out[0].pose is not None and out[0].pose.position_m[0] == pytest.approx(1.0)


def test_interpolate_refuses_wide_gaps_and_releases_after_the_wait() -> None:
    out: list[SyncedFrame[str]] = []
    cfg = SyncConfig(max_gap_ms=20.0, max_extrapolation_ms=5.0, max_wait_ms=30.0)
    sync: InterpolatingSync[str] = InterpolatingSync(cfg, out.append, clock=ClockMapper(identity=True))
    sync.add_state(state(0))
    sync.add_state(state(50_000_000))  # 50 ms gap
    sync.add_frame("gap", capture_remote_ns=25_000_000, arrival_ns=60_000_000)
    assert out[-1].pose is None and sync.stats.unpaired == 1
    sync.add_frame("late", capture_remote_ns=53_000_000, arrival_ns=60_000_000)
    assert len(out) == 1  # waits for a later state
    sync.poll(now_ns=95_000_000)  # 35 ms later: released, newest state 3 ms old -> held
    assert out[-1].frame == "late" and out[-1].pose is not None
    sync.add_frame("stale", capture_remote_ns=80_000_000, arrival_ns=96_000_000)
    sync.poll(now_ns=130_000_000)
    assert out[-1].frame == "stale" and out[-1].pose is None  # 30 ms past the newest state


def test_interpolate_drops_frames_out_of_time_order() -> None:
    out: list[SyncedFrame[str]] = []
    sync: InterpolatingSync[str] = InterpolatingSync(SyncConfig(), out.append,
                                                     clock=ClockMapper(identity=True))
    sync.add_state(state(0))
    sync.add_state(state(10_000_000))
    sync.add_frame("b", 8_000_000, 10_000_000)
    sync.add_frame("a", 4_000_000, 10_000_000)
    assert [o.frame for o in out] == ["b"] and sync.stats.out_of_order == 1


def test_sync_config_validates() -> None:
    with pytest.raises(ValueError, match="policy"):
        SyncConfig(policy="exact")
    with pytest.raises(ValueError, match="max_gap_ms"):
        SyncConfig(max_gap_ms=0)


def test_approximate_frame_sync_pairs_whole_states() -> None:
    out: list[SyncedFrame[str]] = []
    sync: ApproximateFrameSync[str] = ApproximateFrameSync(
        SyncConfig(policy="approximate", time_source="stamp", queue_size=1),
        out.append, clock=ClockMapper(identity=True))
    sync.add_state(state(99, x=9.9))
    sync.add_frame("f", 100, arrival_ns=1000)
    sync.add_state(state(103, x=10.3))
    assert [o.frame for o in out] == ["f"]
    assert out[0].pose is not None and out[0].pose.position_m[0] == pytest.approx(9.9)


# -- interpolate: properties ---------------------------------------------------------------

@settings(max_examples=100, deadline=None)
@given(st.lists(st.integers(1, 30), min_size=2, max_size=120),
       st.lists(st.integers(0, 400), min_size=1, max_size=40),
       st.integers(2, 12), st.integers(1, 6))
def test_interpolate_properties(state_gaps_ms: list[int], frame_ms: list[int], max_gap_ms: int,
                                pending: int) -> None:
    cfg = SyncConfig(max_gap_ms=float(max_gap_ms), max_extrapolation_ms=2.0, max_wait_ms=15.0,
                     state_buffer=50, pending_frames=pending)
    out: list[SyncedFrame[int]] = []
    sync: InterpolatingSync[int] = InterpolatingSync(cfg, out.append, clock=ClockMapper(identity=True))
    stamps = np.cumsum(state_gaps_ms) * 1_000_000
    events = [(int(t), 0, i) for i, t in enumerate(stamps)]
    events += [(int(f) * 1_000_000 + 500_000, 1, int(f) * 1_000_000) for f in frame_ms]
    for now, kind, value in sorted(events):
        if kind == 0:
            sync.add_state(state(int(stamps[value]), x=float(value), seq=value), now_ns=now)
        else:
            sync.add_frame(value, capture_remote_ns=value, arrival_ns=now)
        assert len(sync.states) <= cfg.state_buffer * 1.25 + 1  # bounded memory
        assert sync.pending() <= cfg.pending_frames + 1
    times = [o.capture_local_ns for o in out]
    assert times == sorted(set(times))  # strictly in time order
    for o in out:
        if o.pose is None:
            continue
        before = stamps[stamps <= o.capture_local_ns]
        after = stamps[stamps >= o.capture_local_ns]
        assert len(before) > 0
        if len(after):
            # bracketed: the two states used are within the bound of each other
            assert after[0] - before[-1] <= max_gap_ms * 1_000_000 or \
                o.capture_local_ns - before[-1] <= 2_000_000
        else:
            assert o.capture_local_ns - before[-1] <= 2_000_000  # held at most the extrapolation
