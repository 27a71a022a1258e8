"""A rosbags typestore that knows ROS 2 Jazzy's messages and this project's ``msg_defs``.

rosbags (no rosbag2 runtime needed) serialises and deserialises CDR from message definitions;
``msg_defs`` types are registered from the very ``.msg`` files rosidl built, so type hashes match.
:func:`decode_cdr` is how the predictor node and ``geocond eval BAG`` read their raw CDR inputs.
"""

from __future__ import annotations

import struct
from functools import lru_cache
from pathlib import Path
from typing import Any

from rosbags.serde import SerdeError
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


def decode_cdr(data: bytes | memoryview, msgtype: str) -> Any:
    """Raw CDR -> a rosbags message of ``msgtype`` (``pkg/msg/Name``) from :func:`project_typestore`.

    Primitive arrays (image ``data``, ``intrinsics``, ...) are numpy views of ``data``, not copies,
    so the result keeps ``data`` alive. Like rclpy (and unlike ``Typestore.deserialize_cdr``),
    bytes after the message are ignored: Fast-CDR pads serialised messages to its own size
    estimate (4-8 bytes on ``msg_defs`` messages), which is valid CDR. Raises ``ValueError`` for a
    bad encapsulation header or malformed contents (a field running past the end, an invalid
    string or sequence length), naming ``msgtype`` and rosbags' reason.
    """
    view = memoryview(data)
    if len(view) < 4 or bytes(view[:2]) not in (b"\x00\x00", b"\x00\x01"):
        raise ValueError(f"{msgtype}: not CDR (encapsulation {bytes(view[:4]).hex() or 'missing'}, "
                         f"expected 0000 or 0001 + options)")
    store = project_typestore()
    msgdef = store.get_msgdef(msgtype)
    decode = msgdef.deserialize_cdr_le if view[1] else msgdef.deserialize_cdr_be
    try:
        message, _ = decode(view[4:], 0, msgdef.cls, store)
    except (struct.error, SerdeError, UnicodeDecodeError, ValueError, IndexError) as exc:
        raise ValueError(f"{msgtype}: malformed CDR ({type(exc).__name__}: {exc})") from exc
    return message


def warm_up_decoder(*classes: type) -> None:
    """Build the typestore and rosbags' generated decoders of these rclpy message ``classes`` now
    (a node's first message would otherwise wait ~1 s for them while its reader queue fills)."""
    from rclpy.serialization import serialize_message

    for cls in classes:
        decode_cdr(serialize_message(cls()), f"{cls.__module__.split('.')[0]}/msg/{cls.__name__}")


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
