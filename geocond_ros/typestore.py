"""A rosbags typestore that knows ROS 2 Jazzy's messages and this project's ``msg_defs``.

rosbags (no rosbag2 runtime needed) serialises and deserialises CDR from message definitions;
``msg_defs`` types are registered from the very ``.msg`` files rosidl built, so type hashes match.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

PACKAGE = "msg_defs"


def msg_dir() -> Path:
    """Folder holding the ``msg_defs`` ``.msg`` files: the installed share dir, else the source tree."""
    try:
        from ament_index_python.packages import get_package_share_directory

        installed = Path(get_package_share_directory(PACKAGE)) / "msg"
        if installed.is_dir():
            return installed
    except Exception:  # noqa: BLE001 - ament index absent or package not installed
        pass
    source = Path(__file__).resolve().parent.parent / PACKAGE / "msg"
    if not source.is_dir():
        raise FileNotFoundError(f"no {PACKAGE} .msg files found (looked in the ament index and {source})")
    return source


@lru_cache(maxsize=1)
def project_typestore() -> Typestore:
    """Jazzy typestore with every ``msg_defs/msg/*`` type registered (cached)."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for path in sorted(msg_dir().glob("*.msg")):
        types.update(get_types_from_msg(path.read_text(), f"{PACKAGE}/msg/{path.stem}"))
    store.register(types)
    return store


def project_type_names() -> list[str]:
    """Fully qualified names (``msg_defs/msg/Name``) of the project's messages."""
    return [f"{PACKAGE}/msg/{p.stem}" for p in sorted(msg_dir().glob("*.msg"))]


def canonical_cdr(msg: object, msgtype: str) -> bytes:
    """CDR bytes of an rclpy message with zeroed alignment padding (rclpy/Fast-CDR leaves padding
    uninitialised, so the same message can serialise to different bytes): serialise with rclpy,
    re-serialise with rosbags, which writes zeros. Deterministic for equal contents."""
    from rclpy.serialization import serialize_message

    store = project_typestore()
    return bytes(store.serialize_cdr(store.deserialize_cdr(serialize_message(msg), msgtype), msgtype))
