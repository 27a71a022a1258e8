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


def test_msg_defs_stamp_covers_every_message_and_service():
    setup = (ROOT / "scripts/setup.sh").read_text()
    assert "msg_defs/msg/*.msg" in setup and "msg_defs/srv/*.srv" in setup and "msg_defs/CMakeLists.txt" in setup
    assert "import msg_defs.msg, msg_defs.srv" in setup  # a venv without the services rebuilds too
    cmake = (ROOT / "msg_defs/CMakeLists.txt").read_text()
    interfaces = sorted((ROOT / "msg_defs/msg").glob("*.msg")) + sorted((ROOT / "msg_defs/srv").glob("*.srv"))
    assert any(p.suffix == ".srv" for p in interfaces)
    for path in interfaces:
        entry = f'"{path.parent.name}/{path.name}"'
        assert entry in cmake, f"{path.name} is not in rosidl_generate_interfaces"
    # rosidl refuses to generate services without it
    assert "<depend>service_msgs</depend>" in (ROOT / "msg_defs/package.xml").read_text()
