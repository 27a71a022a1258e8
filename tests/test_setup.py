"""The set-up is idempotent: with nothing changed, a second run installs and builds nothing."""

from __future__ import annotations

import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_second_setup_run_does_no_work():
    proc = subprocess.run(["bash", "scripts/setup.sh"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    work = [ln for ln in proc.stdout.splitlines() if ln.startswith("[setup]")]
    assert work == [], f"setup re-did work with nothing changed: {work}"
    assert "environment check OK" in proc.stdout


def test_msg_defs_stamp_covers_every_message():
    setup = (ROOT / "scripts/setup.sh").read_text()
    assert "msg_defs/msg/*.msg" in setup and "msg_defs/CMakeLists.txt" in setup
    cmake = (ROOT / "msg_defs/CMakeLists.txt").read_text()
    for msg in sorted((ROOT / "msg_defs/msg").glob("*.msg")):
        assert f'"msg/{msg.name}"' in cmake, f"{msg.name} is not in rosidl_generate_interfaces"
