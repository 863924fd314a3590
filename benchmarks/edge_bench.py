"""Edge agent benchmark: synthetic 640x480 at 60 Hz into a loopback subscriber, over shm and TCP.

    .venv/bin/python benchmarks/edge_bench.py --duration-s 20 --json /tmp/edge_bench.json

For each path (Zenoh shared memory on, then off = the TCP path a Pi uses) it runs
``finger-edge run`` as its own process and measures, after a warm-up:

- sustained publish rate (received frames over their publish-time span; goal >= 59.5 Hz)
  beside the rate the source captured at,
- capture-to-receive latency, ``recv wall - capture_wall_ns`` on this one host (goal p99 < 5 ms),
- frames lost (seq gaps) and the agent's own drop counter,
- the agent's CPU per frame and in cores, and its peak resident memory (psutil),
- the floor of this machine: how late a bare 16.7 ms sleep wakes up, measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import psutil
import zenoh

from protocol import keys
from protocol.clock import wall_ns
from protocol.codec import decode
from protocol.images import frame_image
from protocol.messages import FingerStatus, StatusQuery, TactileFrame
from protocol.transport import ZenohSettings, alive_keys, open_session, query

ROOT = Path(__file__).resolve().parents[1]
FID = "bench0"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _pct(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan")}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


class _SleepFloor(threading.Thread):
    """How late a 16.7 ms sleep wakes up on this machine while the benchmark runs."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.late_ms: list[float] = []
        self.stop = threading.Event()

    def run(self) -> None:
        for _ in range(100_000):
            if self.stop.is_set():
                return
            t0 = time.perf_counter()
            time.sleep(1 / 60)
            self.late_ms.append((time.perf_counter() - t0 - 1 / 60) * 1e3)


def run_one(shared_memory: bool, duration_s: float, warmup_s: float, encoding: str,
            width: int, height: int, fps: float) -> dict[str, Any]:
    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / "agent.toml"
        config.write_text(f"[zenoh]\nshared_memory = {'true' if shared_memory else 'false'}\n")
        settings = ZenohSettings(listen=(ep,), connect=(), shared_memory=shared_memory)
        received: list[tuple[int, int, int, int]] = []  # recv wall, capture wall, publish wall, seq
        sizes: list[int] = []
        sample: list[TactileFrame] = []
        lock = threading.Lock()
        measuring = threading.Event()

        def on_frame(s: zenoh.Sample) -> None:
            now = wall_ns()
            data = bytes(s.payload.to_bytes())
            msg = decode(data)
            if not measuring.is_set():
                return
            with lock:
                received.append((now, msg.capture_wall_ns, msg.publish_wall_ns, msg.seq))
                sizes.append(len(data))
                if len(sample) < 5:
                    sample.append(msg)

        with open_session(settings) as session:
            sub = session.declare_subscriber(keys.finger_frame(FID), on_frame)
            proc = subprocess.Popen(
                [sys.executable, "-m", "finger_edge.cli", "run", "--source", "synthetic", "--finger-id", FID,
                 "--width", str(width), "--height", str(height), "--fps", str(fps), "--encoding", encoding,
                 "--duration-s", str(warmup_s + duration_s + 30), "--connect", ep,
                 "--listen", "tcp/127.0.0.1:0", "--config", str(config)],
                cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            try:
                agent = psutil.Process(proc.pid)
                deadline = time.monotonic() + 60
                while not alive_keys(session, keys.ALL_FINGER_ALIVE, 0.2):
                    if time.monotonic() > deadline or proc.poll() is not None:
                        raise RuntimeError("the agent never came up")
                    time.sleep(0.05)
                time.sleep(warmup_s)
                floor = _SleepFloor()
                cpu0, t0 = agent.cpu_times(), time.monotonic()
                status0 = query(session, keys.finger_status(FID), StatusQuery(wall_ns()),
                                expect=FingerStatus).replies[0]
                measuring.set()
                floor.start()
                rss_peak = 0
                end = t0 + duration_s
                while time.monotonic() < end:
                    rss_peak = max(rss_peak, agent.memory_info().rss)
                    time.sleep(0.25)
                measuring.clear()
                cpu1, t1 = agent.cpu_times(), time.monotonic()
                floor.stop.set()
                status1 = query(session, keys.finger_status(FID), StatusQuery(wall_ns()),
                                expect=FingerStatus).replies[0]
            finally:
                proc.terminate()
                rc = proc.wait(timeout=20)
                sub.undeclare()
    with lock:
        rows = list(received)
    for msg in sample:
        frame_image(msg)  # decodable
    seqs = [r[3] for r in rows]
    lost = (seqs[-1] - seqs[0] + 1 - len(seqs)) if seqs else 0
    span_s = (rows[-1][2] - rows[0][2]) / 1e9 if len(rows) > 1 else float("nan")
    cpu_s = (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)
    published = status1.frames_published - status0.frames_published
    return {
        "path": "shm" if shared_memory else "tcp",
        "encoding": encoding,
        "frames": len(rows),
        "rate_hz": (len(rows) - 1) / span_s if len(rows) > 1 else 0.0,
        # What the source delivered: below fps only when this host starved the capture thread
        # for more than two frame periods (the synthetic source then skips grid ticks, as a sensor would).
        "captured_hz": (status1.frames_captured - status0.frames_captured) / (t1 - t0),
        "latency_ms": _pct([(r[0] - r[1]) / 1e6 for r in rows]),
        "publish_to_receive_ms": _pct([(r[0] - r[2]) / 1e6 for r in rows]),
        "lost_on_wire": lost,
        "agent_drops": status1.drops - status0.drops,
        "payload_kb_mean": float(np.mean(sizes)) / 1024 if sizes else 0.0,
        "encode_ms_mean": status1.encode_ms_mean,
        "cpu_ms_per_frame": cpu_s * 1e3 / max(1, published),
        "cpu_cores": cpu_s / (t1 - t0),
        "rss_peak_mib": rss_peak / 2**20,
        "sleep_floor_late_ms": _pct(floor.late_ms),
        "exit_code": rc,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration-s", type=float, default=20.0, help="measured seconds per path")
    parser.add_argument("--warmup-s", type=float, default=2.0)
    parser.add_argument("--encoding", choices=("jpeg", "bgr8"), default="jpeg")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--fps", type=float, default=60.0)
    parser.add_argument("--paths", default="shm,tcp", help="comma list of shm,tcp")
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args()
    results = []
    for path in args.paths.split(","):
        r = run_one(path == "shm", args.duration_s, args.warmup_s, args.encoding, args.width, args.height,
                    args.fps)
        results.append(r)
        lat, floor = r["latency_ms"], r["sleep_floor_late_ms"]
        print(f"{r['path']:>3} {r['encoding']}: {r['rate_hz']:.2f} Hz received over {r['frames']} frames "
              f"(captured {r['captured_hz']:.2f} Hz), latency p50 "
              f"{lat['p50']:.2f} ms p99 {lat['p99']:.2f} ms (sleep floor p50 {floor['p50']:.2f} p99 "
              f"{floor['p99']:.2f} ms), lost {r['lost_on_wire']}, dropped {r['agent_drops']}, "
              f"{r['payload_kb_mean']:.0f} KB, encode {r['encode_ms_mean']:.2f} ms, CPU "
              f"{r['cpu_ms_per_frame']:.2f} ms/frame = {r['cpu_cores']:.2f} cores, "
              f"RSS {r['rss_peak_mib']:.0f} MiB")
    out = {"results": results, "cpu_count": os.cpu_count(), "load_avg_1m": os.getloadavg()[0]}
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
