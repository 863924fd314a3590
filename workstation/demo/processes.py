"""Child processes of the demo: started with their pid tracked, ended by that pid.

Each child's stdout and stderr go to a log file in the demo's output folder, so a
failing child can be diagnosed after the fact (the demo prints the tail of the log
of any child that exits early or with a non-zero code).
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

log = logging.getLogger(__name__)


def python_command(module: str, *args: str) -> list[str]:
    """Run one of this project's CLIs with the interpreter running the demo (same venv)."""
    return [sys.executable, "-m", module, *args]


@dataclass
class ManagedProcess:
    """One child process, stopped with SIGTERM then (if it must) SIGKILL, by its own pid."""

    name: str
    argv: list[str]
    log_path: Path
    env: dict[str, str] | None = None
    proc: subprocess.Popen[bytes] | None = field(default=None, repr=False)
    _log_fh: IO[bytes] | None = field(default=None, repr=False)
    returncode: int | None = None
    killed: bool = False  # needed SIGKILL: it did not stop within its grace time

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def start(self) -> None:
        if self.proc is not None:
            raise RuntimeError(f"{self.name} already started")
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log_fh = self.log_path.open("wb")
        env = dict(os.environ if self.env is None else self.env)
        env.setdefault("PYTHONUNBUFFERED", "1")
        self.proc = subprocess.Popen(self.argv, stdout=self._log_fh, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, env=env)
        log.info("started %s (pid %d): %s", self.name, self.proc.pid, " ".join(self.argv[2:]))

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, grace_s: float = 10.0) -> int:
        """SIGTERM, wait up to ``grace_s``, then SIGKILL; returns the exit code (negative = signal)."""
        if self.proc is None:
            raise RuntimeError(f"{self.name} was never started")
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                log.warning("%s (pid %d) ignored SIGTERM for %.0f s: killing it",
                            self.name, self.proc.pid, grace_s)
                self.killed = True
                self.proc.kill()
                self.proc.wait(timeout=5.0)
        self.returncode = self.proc.returncode
        if self._log_fh is not None:
            self._log_fh.close()
            self._log_fh = None
        return int(self.returncode)

    def log_tail(self, lines: int = 25) -> str:
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])


class ProcessSet:
    """The demo's children; ``stop_all`` ends them in reverse start order and reports exit codes."""

    def __init__(self) -> None:
        self.children: list[ManagedProcess] = []

    def start(self, name: str, argv: Sequence[str], log_path: Path,
              env: dict[str, str] | None = None) -> ManagedProcess:
        p = ManagedProcess(name, list(argv), log_path, env)
        self.children.append(p)
        p.start()
        return p

    def check_alive(self) -> None:
        """Raise if a child has exited on its own (with its log's tail in the message)."""
        for p in self.children:
            if p.proc is not None and p.returncode is None and p.proc.poll() is not None:
                p.returncode = p.proc.returncode
                raise ChildFailed(p)

    def stop(self, p: ManagedProcess, grace_s: float = 10.0) -> int:
        rc = p.stop(grace_s)
        self.children.remove(p)
        return rc

    def stop_all(self, grace_s: float = 10.0) -> dict[str, int]:
        codes: dict[str, int] = {}
        for p in reversed(list(self.children)):
            if p.proc is None:
                continue
            codes[f"{p.name} (pid {p.pid})"] = p.stop(grace_s)
        self.children.clear()
        return codes


class ChildFailed(RuntimeError):
    def __init__(self, p: ManagedProcess) -> None:
        super().__init__(f"{p.name} (pid {p.pid}) exited early with code {p.returncode}; "
                         f"its log {p.log_path} ends:\n{p.log_tail()}")
        self.process = p


def wait_for(condition: object, timeout_s: float, what: str, procs: ProcessSet | None = None,
             poll_s: float = 0.02) -> None:
    """Poll ``condition()`` until true; a child dying meanwhile fails at once."""
    assert callable(condition)
    deadline = time.monotonic() + timeout_s
    while not condition():
        if procs is not None:
            procs.check_alive()
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(poll_s)
