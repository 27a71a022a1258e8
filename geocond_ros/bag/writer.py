"""MCAP rosbag2 writer of :mod:`geocond_ros.bag` (rosbags ``Writer``, rosbag2 Jazzy layout)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Sequence

from geocond_ros.bag.codec import BagError

__all__ = ["BagWriter", "write_bag"]


class BagWriter:
    """rosbag2 MCAP writer (rosbags ``Writer``, version 9) with topics added on the fly.

    ``typestore`` resolves message definitions (default: the project's, Jazzy + ``msg_defs``).
    :meth:`flush` closes the pending chunk and flushes the file, so a process killed later loses
    nothing written before (the file then lacks its summary and ``metadata.yaml``; :class:`BagReader`
    still replays it). It relies on rosbags' MCAP storage internals (0.11.x) and is a no-op if
    they change. :meth:`close` writes the summary and ``metadata.yaml``.
    """

    def __init__(self, path: str | Path, *, typestore: Any = None, compress: bool = False) -> None:
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

        if typestore is None:
            from geocond_ros.typestore import project_typestore

            typestore = project_typestore()
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"bag {self.path}: exists already (rosbags never overwrites)")
        self._typestore = typestore
        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        if compress:
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._writer.open()
        self._conns: dict[str, Any] = {}
        self.message_count = 0
        self._closed = False

    @property
    def topics(self) -> dict[str, str]:
        """Topic -> message type of the connections added so far."""
        return {t: c.msgtype for t, c in self._conns.items()}

    def add_topic(self, topic: str, msgtype: str, offered_qos: Sequence[Any] = ()) -> None:
        """Register ``topic`` with ``pkg/msg/Type``; ``offered_qos``: ``rosbags.interfaces.Qos`` list."""
        if topic in self._conns:
            if self._conns[topic].msgtype != msgtype:
                raise BagError(f"topic {topic}: already recorded as {self._conns[topic].msgtype}, not {msgtype}")
            return
        if msgtype not in self._typestore.fielddefs:
            raise BagError(f"topic {topic}: message type {msgtype!r} unknown to the typestore")
        self._conns[topic] = self._writer.add_connection(topic, msgtype, typestore=self._typestore,
                                                         offered_qos_profiles=list(offered_qos))

    def write(self, topic: str, log_time_ns: int, data: bytes | memoryview) -> None:
        """Append one serialized message (CDR) with its log time (ns)."""
        conn = self._conns.get(topic)
        if conn is None:
            raise BagError(f"topic {topic}: not added (call add_topic first)")
        self._writer.write(conn, int(log_time_ns), data)
        self.message_count += 1

    def flush(self) -> bool:
        """Write the pending chunk to disk now; ``False`` when not supported by this rosbags."""
        storage = getattr(self._writer, "storage", None)
        chunk = getattr(storage, "chunk", None)
        if storage is None or chunk is None or not hasattr(storage, "close_chunk"):
            return False
        if chunk.bio.tell():
            storage.close_chunk()
        storage.bio.flush()
        return True

    def close(self) -> None:
        """Write the summary and ``metadata.yaml`` (idempotent)."""
        if not self._closed:
            self._closed = True
            self._writer.close()

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def write_bag(path: str | Path, messages: Iterable[tuple[str, str, int, bytes]], *, typestore: Any = None,
              compress: bool = False) -> Path:
    """Write ``(topic, msgtype, log_time_ns, cdr_bytes)`` tuples into a new bag folder ``path``."""
    with BagWriter(path, typestore=typestore, compress=compress) as w:
        for topic, msgtype, t, data in messages:
            w.add_topic(topic, msgtype)
            w.write(topic, t, data)
    return Path(path)
