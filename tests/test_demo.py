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
