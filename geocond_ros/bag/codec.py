"""MCAP record layer of :mod:`geocond_ros.bag`: opcodes, struct layouts, the public record types
(:class:`BagError`, :class:`BagIssue`, :class:`BagTopic`, :class:`BagMessage`) and the parsers of
schema / channel records, the QoS of a channel and chunk decompression (uncompressed, zstd, lz4).

All integers little-endian (MCAP spec); strings are ``uint32`` length + UTF-8 bytes.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

from geocond_core.errors import GeoCondError

__all__ = ["MCAP_MAGIC", "BagError", "BagIssue", "BagMessage", "BagTopic"]

MCAP_MAGIC = b"\x89MCAP0\r\n"
_OPS = {
    0x01: "Header", 0x02: "Footer", 0x03: "Schema", 0x04: "Channel", 0x05: "Message", 0x06: "Chunk",
    0x07: "MessageIndex", 0x08: "ChunkIndex", 0x09: "Attachment", 0x0A: "AttachmentIndex",
    0x0B: "Statistics", 0x0C: "Metadata", 0x0D: "MetadataIndex", 0x0E: "SummaryOffset", 0x0F: "DataEnd",
}
_COMPRESSIONS = ("", "zstd", "lz4")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_MSG_HDR = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK_HDR = struct.Struct("<QQQI")  # start, end, uncompressed size, crc


class BagError(GeoCondError, RuntimeError):
    """A bag cannot be opened, or (``strict`` reading) is damaged; the message says where."""


@dataclass(frozen=True)
class BagIssue:
    """A damaged part of a bag.

    Attributes:
        file: the ``.mcap`` file (the bag folder for ``"missing"``).
        offset: ``-1`` for ``"missing"`` (a whole-bag count check), else the byte offset in ``file``
            of the damaged record (for damage inside a compressed chunk: the chunk record's offset;
            ``detail`` gives the offset in the decompressed data).
        message_index: index of the first message affected: the number of intact messages read
            before the damage (the :attr:`BagMessage.index` the next intact message gets).
        kind: ``"truncated"``, ``"corrupt"`` or ``"missing"`` (count mismatch).
        detail: what is wrong.
    """

    file: str
    offset: int
    message_index: int
    kind: str
    detail: str

    def __str__(self) -> str:
        if self.offset < 0:
            return f"{self.kind} messages in bag {self.file}: {self.detail}"
        return (f"{self.kind} bag {self.file} at byte offset {self.offset}, first affected message index "
                f"{self.message_index}: {self.detail}")


@dataclass(frozen=True)
class BagTopic:
    """One topic of a bag: name, ``pkg/msg/Type``, offered QoS profiles (``rosbags.interfaces.Qos``)
    and the message count the bag claims (``None`` when unknown)."""

    name: str
    msgtype: str
    offered_qos: tuple = ()
    message_count: int | None = None


@dataclass(frozen=True)
class BagMessage:
    """One serialized message: ``index`` (0-based position among the intact messages of the bag in
    bag order, equal to the bag position when nothing is damaged), topic, type, log time (ns), raw
    CDR ``data``, and where it lies (``file``, byte ``offset`` of its record; of its chunk record
    for compressed chunks)."""

    index: int
    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes
    file: str
    offset: int


class _Damage(Exception):
    def __init__(self, kind: str, offset: int, detail: str) -> None:
        super().__init__(detail)
        self.kind, self.offset, self.detail = kind, offset, detail


def _string(buf: Any, pos: int, end: int) -> tuple[str, int]:
    if pos + 4 > end:
        raise ValueError("string length past the record end")
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    if pos + n > end:
        raise ValueError(f"string of {n} bytes past the record end")
    return bytes(buf[pos: pos + n]).decode("utf-8"), pos + n


def _parse_schema(buf: Any, pos: int, end: int) -> tuple[int, str]:
    (sid,) = _U16.unpack_from(buf, pos)
    name, _ = _string(buf, pos + 2, end)
    return sid, name


def _parse_channel(buf: Any, pos: int, end: int) -> tuple[int, int, str, dict[str, str]]:
    cid, sid = struct.unpack_from("<HH", buf, pos)
    topic, p = _string(buf, pos + 4, end)
    _enc, p = _string(buf, p, end)
    (mlen,) = _U32.unpack_from(buf, p)
    p += 4
    mend = p + mlen
    if mend > end:
        raise ValueError("channel metadata past the record end")
    meta = {}
    while p < mend:
        k, p = _string(buf, p, mend)
        v, p = _string(buf, p, mend)
        meta[k] = v
    return cid, sid, topic, meta


def _qos_of(meta: dict[str, str]) -> tuple:
    text = meta.get("offered_qos_profiles", "")
    if not text:
        return ()
    try:
        from rosbags.rosbag2.metadata import parse_qos

        return tuple(parse_qos(text))
    except Exception:  # noqa: BLE001 - QoS text is advisory
        return ()


def _decompress(data: Any, compression: str, size: int | None) -> bytes:
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        try:
            from compression import zstd  # type: ignore[import-not-found]
        except ImportError:
            from backports import zstd  # type: ignore[no-redef]
        if size is None:  # partial input: decompress what is there
            return zstd.ZstdDecompressor().decompress(bytes(data))
        return zstd.decompress(bytes(data))
    if compression == "lz4":
        import lz4.frame

        if size is None:
            return lz4.frame.LZ4FrameDecompressor().decompress(bytes(data))
        return lz4.frame.decompress(bytes(data))
    raise ValueError(f"unsupported chunk compression {compression!r}")
