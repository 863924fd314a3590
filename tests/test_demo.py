"""The demo's process set on a free loopback port: it starts, runs one push, and every child
exits 0 after SIGTERM; its recording and JSON are read back."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import psutil
import pytest

from tests.conftest import free_port
from tests.waiting import wait_until
from workstation.demo.demo import DemoConfig, run_demo
from workstation.demo.processes import ProcessSet


@pytest.mark.slow
def test_demo_runs_one_push_and_shuts_down_cleanly(tmp_path: Path) -> None:
    lines: list[str] = []
    cfg = DemoConfig(port=free_port(), controllers=("open-loop",), zones=(3,), pushes=1,
                     # open loop needs no model: a missing folder makes `run` go on without s_t
                     model=tmp_path / "no-model", out_dir=tmp_path, run_rrd=True,
                     startup_timeout_s=120.0, push_timeout_s=60.0, total_timeout_s=240.0)
    me = psutil.Process()
    before = {c.pid for c in me.children(recursive=True)}
    rc = run_demo(cfg, say=lines.append)
    text = "\n".join(lines)
    assert rc == 0, text
    assert "open-loop zone 3 push 1" in text and "3 processes ended cleanly" in text, text
    assert "Table 6.1" in text
    # every child it started is gone
    assert {c.pid for c in me.children(recursive=True)} - before == set()

    rows = json.loads((tmp_path / "demo.json").read_text())["rows"]
    assert [(r["controller"], r["zone"], r["trials"]) for r in rows] == [("open-loop", 3, 1)]
    assert rows[0]["max_disp_mean"] > 0.0  # the stem was touched and moved along the finger

    from rerun.chunk import RrdReader  # the recording holds the pushed stem's ground truth

    paths = {str(c.entity_path) for c in RrdReader(str(tmp_path / "demo.rrd")).store().stream()}
    assert any(p.endswith("pushes/z3/p1/open-loop/s_true") for p in paths), paths
    assert (tmp_path / "run-open-loop.rrd").stat().st_size > 0



@pytest.mark.slow
def test_the_demo_pd_finds_a_stem_near_the_tip_and_acts_on_it(tmp_path: Path) -> None:
    """The demo's zone 1 (a stem between the middle and the tip) with the shipped folder: the
    controller declares contact and turns the wrist. With the 64 x 64 contact score it never
    declared contact there, and the demo flagged the push (issue 19, the fifth look)."""
    lines: list[str] = []
    cfg = DemoConfig(port=free_port(), controllers=("pd",), zones=(1,), pushes=1, out_dir=tmp_path,
                     run_rrd=False, startup_timeout_s=120.0, push_timeout_s=60.0, total_timeout_s=240.0)
    rc = run_demo(cfg, say=lines.append)
    text = "\n".join(lines)
    assert rc == 0, text
    assert "never detected contact" not in text, text
    rows = json.loads((tmp_path / "demo.json").read_text())["rows"]
    assert [(r["controller"], r["zone"], r["trials"]) for r in rows] == [("pd", 1, 1)]
    assert rows[0]["action_integral_mean"] > 0.1, rows  # PD turned the wrist
    log = (tmp_path / "demo-logs" / "run-pd.log").read_text()
    assert "contact at s=" in log, log[-2000:]

def test_a_child_that_ignores_sigterm_is_killed_by_its_pid(tmp_path: Path) -> None:
    procs = ProcessSet()
    # A real interpreter that ignores SIGTERM (as a hung child would) and says when it is up.
    code = ("import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
            "print('ready', flush=True); time.sleep(60)")
    p = procs.start("stubborn", [sys.executable, "-c", code], tmp_path / "stubborn.log")
    wait_until(lambda: "ready" in (tmp_path / "stubborn.log").read_text(), 20.0, "the child to start")
    codes = procs.stop_all(grace_s=0.5)
    assert p.killed
    assert list(codes.values()) == [-9]
    assert not psutil.pid_exists(p.pid or -1) or psutil.Process(p.pid).status() == psutil.STATUS_ZOMBIE


def test_push_scoring_pairs_truth_with_the_nearest_telemetry() -> None:
    from workstation.demo.demo import PushRecord, _result

    rec = PushRecord("pd", 1, 1, push_id=1, start_wall_ns=1_000_000_000)
    period = round(1e9 / 60)
    for k in range(30):
        ns = rec.start_wall_ns + k * period
        rec.frames.append((ns, 0.5 + 0.01 * k if k >= 5 else None))
        if k % 3:  # telemetry mapped 2 ms off the sim's stamp; every third frame has none
            rec.actions[ns + 2_000_000] = 0.1 * k
            rec.s_est[ns + 2_000_000] = 0.5
    r = _result(rec, seed=3, direction=1, scene="single")
    assert r.action_rad_s[1] == 0.1 and r.action_rad_s[3] == r.action_rad_s[2] == 0.2  # held when missing
    assert r.metrics.first_contact_s == 5 * period / 1e9
    assert r.metrics.max_disp > 0.2 and r.metrics.action_integral > 0.0


@pytest.mark.slow
def test_a_fleet_demo_pushes_every_robot_and_prints_a_table_per_finger(tmp_path: Path) -> None:
    lines: list[str] = []
    cfg = DemoConfig(port=free_port(), controllers=("open-loop",), zones=(3,), pushes=1, fingers=2,
                     model=tmp_path / "no-model", out_dir=tmp_path, run_rrd=False,
                     startup_timeout_s=150.0, push_timeout_s=90.0, total_timeout_s=400.0)
    rc = run_demo(cfg, say=lines.append)
    text = "\n".join(lines)
    assert rc == 0, text
    # 2 finger agents, 2 sim bridges (one per robot) and one controller for both
    assert "5 processes ended cleanly" in text, text
    for finger, robot in (("finger0", "panda0"), ("finger1", "panda1")):
        assert f"{finger} open-loop zone 3 push 1" in text, text
        assert f"Comparison {finger} on {robot}" in text, text
        rows = json.loads((tmp_path / f"demo-{finger}.json").read_text())["rows"]
        assert [(r["controller"], r["zone"], r["trials"]) for r in rows] == [("open-loop", 3, 1)]
        assert rows[0]["max_disp_mean"] > 0.0  # this finger's own stem was touched
    assert json.loads((tmp_path / "demo.json").read_text()) == \
        json.loads((tmp_path / "demo-finger0.json").read_text())
    run_log = (tmp_path / "demo-logs" / "run-open-loop.log").read_text()
    assert "finger0 -> panda0" in run_log and "finger1 -> panda1" in run_log
