"""Rerun output: --rerun specs, the loopback-only gRPC server, values read back from a file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import psutil
import pytest
from rerun.chunk import RrdReader

from tests.conftest import free_port
from tests.waiting import wait_until
from workstation.viz.rerun_log import RerunLogger, RerunSpec


def test_specs_parse_and_reject() -> None:
    assert RerunSpec.parse("spawn").kind == "spawn"
    assert RerunSpec.parse("save:a/b.rrd").path == Path("a/b.rrd")
    assert RerunSpec.parse("serve").port == 9876 and RerunSpec.parse("serve:9000").port == 9000
    assert RerunSpec.parse("connect:rerun+http://127.0.0.1:9876/proxy").url == \
        "rerun+http://127.0.0.1:9876/proxy"
    for bad in ("save", "save:", "serve:http", "serve:70000", "connect:", "web", "spawn:x"):
        with pytest.raises(ValueError, match="rerun"):
            RerunSpec.parse(bad)


def test_serve_binds_loopback_only_and_records_at_once(tmp_path: Path) -> None:
    port = free_port()
    rrd = tmp_path / "s.rrd"
    viz = RerunLogger([RerunSpec("serve", port=port), RerunSpec("save", path=rrd)])
    try:
        def listeners() -> list[str]:
            return [c.laddr.ip for c in psutil.net_connections("tcp")
                    if c.status == psutil.CONN_LISTEN and c.laddr.port == port]
        wait_until(lambda: bool(listeners()), 5, "the gRPC server to listen")
        assert set(listeners()) == {"127.0.0.1"}
        assert viz.serve_url == f"rerun+http://127.0.0.1:{port}/proxy"
        viz.frame(7, 1_700_000_000_000_000_000, np.zeros((48, 64, 3), np.uint8), None)
        viz.event("contact at s=0.400", seq=7, capture_ns=1_700_000_000_000_000_000)
    finally:
        viz.close()
    paths = {c.entity_path for c in RrdReader(rrd).store().stream()}
    assert {"/finger0/image", "/events"} <= paths


def test_step_values_and_the_prediction_fan_read_back(tmp_path: Path) -> None:
    rrd = tmp_path / "v.rrd"
    viz = RerunLogger([RerunSpec("save", path=rrd)], horizon=3)
    t0, period = 1_700_000_000_000_000_000, 1 / 60
    preds = np.full((3, 3, 64, 64), 0.5, np.float32)
    for seq in range(4):
        viz.frame(seq, t0 + seq * 16_666_667, None, np.zeros((3, 64, 64), np.float32))
        viz.step(seq, t0 + seq * 16_666_667, s_t=0.4 + 0.01 * seq, s_ref=0.4, s_hat=(0.5, 0.6, 0.7),
                 error=(0.1, 0.2, 0.3), command_rad_s=-0.1 * seq, raw_rad_s=-0.2, contact_score=0.1,
                 compute_ms=5.0, frame_age_ms=3.0, skipped=0, predictions=preds, frame_period_s=period)
    viz.close()
    values: dict[str, list[tuple[int, float]]] = {}
    for chunk in RrdReader(rrd).store().stream():
        rb = chunk.to_record_batch()
        if "Scalars:scalars" in rb.schema.names:
            rows = zip(rb.column("frame").to_pylist(), rb.column("Scalars:scalars").to_pylist(), strict=True)
            values.setdefault(chunk.entity_path, []).extend((f, v[0]) for f, v in rows)
    assert sorted(values["/finger0/s/t"]) == [(k, pytest.approx(0.4 + 0.01 * k)) for k in range(4)]
    assert sorted(values["/ctrl/yaw/command"]) == [(k, pytest.approx(-0.1 * k)) for k in range(4)]
    # the fan is logged at the frame it predicts: k03 made at frame 0 sits at frame 3
    assert sorted(values["/finger0/s/pred/k03"])[0] == (3, pytest.approx(0.7))
    checks = {c.entity_path for c in RrdReader(rrd).store().stream() if "/check/" in c.entity_path}
    assert checks == {"/finger0/check/k01", "/finger0/check/k02", "/finger0/check/k03"}
