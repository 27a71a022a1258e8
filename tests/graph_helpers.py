"""Start node processes for integration tests and wait for them to be ready."""

from __future__ import annotations

import os
import selectors
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BAG = ROOT / "bags" / "demo"


class NodeProcess:
    """A ``python -m geocond_ros.nodes.<name>`` child whose output is collected."""

    def __init__(self, name: str, *args: str) -> None:
        self.name = name
        self.proc = subprocess.Popen([sys.executable, "-u", "-m", f"geocond_ros.nodes.{name}", *args],
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
                                     env=dict(os.environ))
        self.lines: list[str] = []

    def wait_for(self, text: str, timeout: float = 60.0) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.proc.stdout, selectors.EVENT_READ)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if any(text in ln for ln in self.lines):
                return
            if self.proc.poll() is not None and not sel.select(0):
                break
            if sel.select(0.2):
                line = self.proc.stdout.readline()
                if line:
                    self.lines.append(line.rstrip())
        raise AssertionError(f"{self.name} did not print {text!r}; output:\n" + "\n".join(self.lines))

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 20.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            rc = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait()
        out = self.proc.stdout.read()
        if out:
            self.lines.extend(out.splitlines())
        return rc

    def output(self) -> str:
        return "\n".join(self.lines)
