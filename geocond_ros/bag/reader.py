"""Fault-tolerant sequential MCAP reader of :mod:`geocond_ros.bag` (see the package docstring:
message order, damage reported as :class:`~geocond_ros.bag.codec.BagIssue` and reading on)."""

from __future__ import annotations

import mmap
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

from geocond_ros.bag.codec import (_CHUNK_HDR, _COMPRESSIONS, _MSG_HDR, _OPS, _U32, _U64, MCAP_MAGIC, BagError,
                                   BagIssue, BagMessage, BagTopic, _Damage, _decompress, _parse_channel,
                                   _parse_schema, _qos_of, _string)

__all__ = ["BagReader", "mcap_files", "read_messages"]


def mcap_files(path: str | Path) -> tuple[list[Path], dict | None]:
    """The ``.mcap`` files of a bag and its parsed ``metadata.yaml`` (or ``None``).

    ``path`` is a bag folder or one ``.mcap`` file. Files come from ``metadata.yaml``'s
    ``relative_file_paths`` when it is readable and they exist, else every ``*.mcap`` (sorted).
    """
    p = Path(path)
    if p.is_file():
        return [p], None
    if not p.is_dir():
        raise BagError(f"bag {p}: no such file or folder")
    meta = None
    mfile = p / "metadata.yaml"
    if mfile.is_file():
        import yaml

        try:
            meta = yaml.safe_load(mfile.read_text())["rosbag2_bagfile_information"]
            files = [p / f for f in meta.get("relative_file_paths", [])]
            if files and all(f.is_file() for f in files):
                if str(meta.get("storage_identifier", "mcap")) != "mcap":
                    raise BagError(f"bag {p}: storage {meta.get('storage_identifier')!r} is not mcap")
                return files, meta
        except BagError:
            raise
        except Exception:  # noqa: BLE001 - unreadable metadata: fall back to the files present
            meta = None
    files = sorted(p.glob("*.mcap"))
    if not files:
        raise BagError(f"bag {p}: no .mcap file in the folder")
    return files, meta


# --------------------------------------------------------------------------- low-level parsing


@dataclass
class _FileState:
    path: Path
    schemas: dict[int, str] = field(default_factory=dict)
    channels: dict[int, tuple[str, str, tuple]] = field(default_factory=dict)  # id -> topic, type, qos
    chunk_offsets: list[int] = field(default_factory=list)
    summary_start: int = 0
    footer_ok: bool = False
    stats_count: int | None = None
    stats_start: int | None = None
    stats_channel_counts: dict[int, int] = field(default_factory=dict)


# --------------------------------------------------------------------------- reader
class BagReader:
    """Fault-tolerant sequential reader of an MCAP rosbag2 bag (see the module doc).

    ``issues`` holds the problems found while opening (e.g. a corrupt summary) and during the
    latest :meth:`messages` pass.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.files, self.metadata = mcap_files(self.path)
        self._open_issues: list[BagIssue] = []
        self._pass_issues: list[BagIssue] = []
        self._states = [self._read_summary(f) for f in self.files]
        self._topics: dict[str, BagTopic] | None = None

    # ------------------------------------------------------------------ summary / metadata
    def _issue(self, target: list[BagIssue], f: Path, offset: int, index: int, kind: str, detail: str) -> None:
        target.append(BagIssue(str(f), int(offset), int(index), kind, detail))

    def _read_summary(self, f: Path) -> _FileState:
        st = _FileState(f)
        size = f.stat().st_size
        if size < len(MCAP_MAGIC) * 2 + 29:
            return st
        with f.open("rb") as fh:
            fh.seek(size - 37)
            tail = fh.read(37)
            if tail[-8:] != MCAP_MAGIC or tail[0] != 0x02 or _U64.unpack_from(tail, 1)[0] != 20:
                return st  # no footer: truncated (the data scan reports it)
            st.footer_ok = True
            (summary_start,) = _U64.unpack_from(tail, 9)
            if not summary_start:
                return st
            if not 8 <= summary_start <= size - 37:
                self._issue(self._open_issues, f, size - 37, 0, "corrupt",
                            f"footer points to a summary at {summary_start}, outside the file")
                return st
            fh.seek(summary_start)
            buf = fh.read(size - 37 - summary_start)
        schemas: dict[int, str] = {}
        raw_channels: dict[int, tuple[int, str, dict]] = {}
        pos = 0
        try:
            while pos < len(buf):
                if pos + 9 > len(buf):
                    raise ValueError("record header past the summary end")
                op = buf[pos]
                (n,) = _U64.unpack_from(buf, pos + 1)
                s, e = pos + 9, pos + 9 + n
                if op not in _OPS or e > len(buf):
                    raise ValueError(f"bad record (opcode 0x{op:02x}, length {n})")
                if op == 0x03:
                    sid, name = _parse_schema(buf, s, e)
                    schemas[sid] = name
                elif op == 0x04:
                    cid, sid, topic, meta = _parse_channel(buf, s, e)
                    raw_channels[cid] = (sid, topic, meta)
                elif op == 0x08:
                    st.chunk_offsets.append(_U64.unpack_from(buf, s + 16)[0])
                elif op == 0x0B:
                    count, _ns, _nc, _na, _nm, _nch, t0, _t1 = struct.unpack_from("<QHIIIIQQ", buf, s)
                    (mlen,) = _U32.unpack_from(buf, s + 42)
                    counts = {}
                    for k in range(mlen // 10):
                        cid, c = struct.unpack_from("<HQ", buf, s + 46 + 10 * k)
                        counts[cid] = c
                    st.stats_count, st.stats_start, st.stats_channel_counts = count, t0, counts
                pos = e
        except (ValueError, struct.error, UnicodeDecodeError) as exc:
            self._issue(self._open_issues, f, summary_start + pos, 0, "corrupt",
                        f"summary section unreadable ({exc}); ignoring it")
            st.chunk_offsets.clear()
            st.stats_count = None
            st.stats_channel_counts = {}
            return st
        st.summary_start = summary_start
        st.schemas = schemas
        for cid, (sid, topic, meta) in raw_channels.items():
            st.channels[cid] = (topic, schemas.get(sid, ""), _qos_of(meta))
        st.chunk_offsets.sort()
        return st

    @property
    def topics(self) -> dict[str, BagTopic]:
        """Topics of the bag: from the MCAP summaries, else ``metadata.yaml``, else a scan."""
        if self._topics is None:
            self._topics = self._collect_topics()
        return dict(self._topics)

    def _collect_topics(self) -> dict[str, BagTopic]:
        counts: dict[str, int | None] = {}
        if self.metadata is not None:
            for t in self.metadata.get("topics_with_message_count", []) or []:
                counts[t["topic_metadata"]["name"]] = int(t.get("message_count", 0))
        found: dict[str, BagTopic] = {}
        if all(st.channels for st in self._states):
            summed: dict[str, int] = {}
            for st in self._states:
                for cid, (topic, msgtype, qos) in st.channels.items():
                    if topic not in found:
                        found[topic] = BagTopic(topic, msgtype, qos, None)
                    if st.stats_count is not None:
                        summed[topic] = summed.get(topic, 0) + st.stats_channel_counts.get(cid, 0)
            all_stats = all(st.stats_count is not None for st in self._states)
            return {k: BagTopic(v.name, v.msgtype, v.offered_qos,
                                counts.get(k, summed.get(k) if all_stats else None)) for k, v in found.items()}
        if self.metadata is not None and self.metadata.get("topics_with_message_count"):
            from rosbags.rosbag2.metadata import parse_qos

            for t in self.metadata["topics_with_message_count"]:
                tm = t["topic_metadata"]
                try:
                    qos = tuple(parse_qos(tm.get("offered_qos_profiles", "")))
                except Exception:  # noqa: BLE001
                    qos = ()
                found[tm["name"]] = BagTopic(tm["name"], tm["type"], qos, int(t.get("message_count", 0)))
            return found
        # last resort: scan the data for channel records
        keep = self._pass_issues
        for _ in self._scan(None, want_data=False):
            pass
        self._pass_issues = keep
        for st in self._states:
            for topic, msgtype, qos in st.channels.values():
                found.setdefault(topic, BagTopic(topic, msgtype, qos, None))
        return found

    @property
    def message_count(self) -> int | None:
        """Total number of messages the bag claims (``metadata.yaml`` or MCAP statistics)."""
        if self.metadata is not None and "message_count" in self.metadata:
            return int(self.metadata["message_count"])
        if all(st.stats_count is not None for st in self._states):
            return sum(int(st.stats_count or 0) for st in self._states)
        return None

    @property
    def start_time_ns(self) -> int | None:
        """Log time of the bag's first message (``metadata.yaml`` / statistics), ``None`` if unknown."""
        if self.metadata is not None:
            try:
                return int(self.metadata["starting_time"]["nanoseconds_since_epoch"])
            except (KeyError, TypeError, ValueError):
                pass
        starts = [st.stats_start for st in self._states if st.stats_start is not None and st.stats_count]
        return min(starts) if starts else None

    @property
    def issues(self) -> list[BagIssue]:
        """Problems found at open time plus those of the latest :meth:`messages` pass."""
        return self._open_issues + self._pass_issues

    # ------------------------------------------------------------------ messages
    def messages(self, topics: Iterable[str] | None = None, *, start_ns: int | None = None) -> Iterator[BagMessage]:
        """Yield every intact message (optionally of ``topics`` only, log time >= ``start_ns``).

        Problems are appended to :attr:`issues` as they are met; when the pass ends, per-topic
        counts are checked against what the bag claims (``"missing"`` issues).
        """
        wanted = None if topics is None else set(topics)
        for m in self._scan(wanted, want_data=True):
            if start_ns is None or m.log_time_ns >= start_ns:
                yield m

    def _claimed_counts(self) -> dict[str, int]:
        """Per-topic message counts the bag claims (``metadata.yaml``, else MCAP statistics)."""
        if self.metadata is not None and self.metadata.get("topics_with_message_count"):
            return {t["topic_metadata"]["name"]: int(t.get("message_count", 0))
                    for t in self.metadata["topics_with_message_count"]}
        if not self._states or not all(st.stats_count is not None for st in self._states):
            return {}
        out: dict[str, int] = {}
        for st in self._states:
            for cid, (topic, _t, _q) in st.channels.items():
                out[topic] = out.get(topic, 0) + st.stats_channel_counts.get(cid, 0)
        return out

    def _scan(self, wanted: set[str] | None, want_data: bool) -> Iterator[BagMessage]:
        self._pass_issues = []
        issues = self._pass_issues
        index = 0
        per_topic: dict[str, int] = {}
        for st in self._states:
            for m in self._scan_file(st, wanted, want_data, index, issues, per_topic):
                if m.data is not None:
                    yield m
            index = self._next_index
        for name, claimed in self._claimed_counts().items():
            if wanted is not None and name not in wanted:
                continue
            got = per_topic.get(name, 0)
            if got < claimed:
                issues.append(BagIssue(str(self.path), -1, index, "missing",
                                       f"topic {name}: the bag claims {claimed} messages, {got} intact "
                                       f"({claimed - got} lost)"))

    def _scan_file(self, st: _FileState, wanted: set[str] | None, want_data: bool, index: int,
                   issues: list[BagIssue], per_topic: dict[str, int]) -> Iterator[BagMessage]:
        """Sequential pass over one file; ``self._next_index`` holds the index after the file."""
        f = st.path
        self._next_index = index
        size = f.stat().st_size
        if size < 8:
            issues.append(BagIssue(str(f), 0, index, "truncated", f"file of {size} bytes has no MCAP header"))
            return
        with f.open("rb") as fh:
            mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        mv = memoryview(mm)
        state = {"index": index}

        def emit(cid: int, log_time: int, data: Any, offset: int) -> BagMessage:
            ch = st.channels.get(cid)
            if ch is None:
                raise _Damage("corrupt", offset, f"message on unknown channel id {cid}")
            topic, msgtype, _ = ch
            i = state["index"]
            state["index"] = self._next_index = i + 1
            per_topic[topic] = per_topic.get(topic, 0) + 1
            keep = want_data and (wanted is None or topic in wanted)
            return BagMessage(i, topic, msgtype, log_time, bytes(data) if keep else None,  # type: ignore[arg-type]
                              str(f), offset)

        def damaged(kind: str, offset: int, detail: str) -> None:
            issues.append(BagIssue(str(f), offset, state["index"], kind, detail))

        try:
            if bytes(mv[:8]) != MCAP_MAGIC:
                damaged("corrupt", 0, f"not an MCAP file (magic {bytes(mv[:8])!r})")
                return
            if st.summary_start:
                end = st.summary_start
            elif st.footer_ok:
                end = size - 37
            else:
                end = size
            pos = 8
            closed = False  # met DataEnd / Footer
            while pos < end:
                rec = pos
                if end - pos < 9:
                    damaged("truncated", pos, f"record header needs 9 bytes, {end - pos} present (file cut)")
                    closed = True
                    break
                op = mv[pos]
                (n,) = _U64.unpack_from(mv, pos + 1)
                s, e = pos + 9, pos + 9 + n
                if op not in _OPS or e > end and st.footer_ok:
                    # a complete file with a bad opcode or length: corruption; resync on a chunk
                    why = (f"invalid record opcode 0x{op:02x}" if op not in _OPS
                           else f"{_OPS[op]} record length {n} runs past the data end at byte {end}")
                    nxt = self._resync(mm, st, pos, end)
                    damaged("corrupt", pos, why + (f"; resuming at the chunk at byte {nxt}" if nxt else
                                                   "; nothing readable after it"))
                    if not nxt:
                        closed = True
                        break
                    pos = nxt
                    continue
                if e > end:
                    # truncated file: recover what a cut chunk still holds
                    detail = f"{_OPS[op]} record needs {n} bytes, {end - s} present (file cut)"
                    if op == 0x06:
                        try:
                            yield from self._chunk(mv, st, s, end, rec, emit, partial=True, issues=issues,
                                                   state=state)
                        except _Damage as d:
                            detail += f"; {d.detail}"
                    damaged("truncated", rec, detail)
                    closed = True
                    break
                try:
                    if op == 0x03:
                        sid, name = _parse_schema(mv, s, e)
                        st.schemas[sid] = name
                    elif op == 0x04:
                        cid, sid, topic, meta = _parse_channel(mv, s, e)
                        if cid not in st.channels:
                            st.channels[cid] = (topic, st.schemas.get(sid, ""), _qos_of(meta))
                    elif op == 0x05:
                        if n < 22:
                            raise _Damage("corrupt", rec, f"message record length {n} < 22")
                        cid, _seq, log_time, _pub = _MSG_HDR.unpack_from(mv, s)
                        yield emit(cid, log_time, mv[s + 22: e], rec)
                    elif op == 0x06:
                        yield from self._chunk(mv, st, s, e, rec, emit, partial=False, issues=issues, state=state)
                    elif op in (0x0F, 0x02):
                        closed = True
                        break
                except _Damage as d:
                    damaged(d.kind, d.offset, d.detail)
                except (ValueError, struct.error, UnicodeDecodeError) as exc:
                    damaged("corrupt", rec, f"{_OPS[op]} record: {exc}")
                pos = e
            if not st.footer_ok and not closed:
                damaged("truncated", size, "file ends without DataEnd record and footer (the writer never "
                                           "closed it)")
            elif not st.footer_ok:
                if not any(i.kind == "truncated" and i.file == str(f) for i in issues):
                    damaged("truncated", size, "summary and footer missing (file cut after the data section)")
        finally:
            mv.release()
            try:
                mm.close()
            except BufferError:  # a caller still holds a view; the map goes with it
                pass

    def _chunk(self, mm: Any, st: _FileState, s: int, e: int, rec: int, emit: Any, *, partial: bool,
               issues: list[BagIssue], state: dict) -> Iterator[BagMessage]:
        """Messages of the chunk record ``rec`` (content ``[s, e)``), in log-time order.

        For a corrupt inner record the messages before it are yielded and an issue is recorded;
        ``partial`` (a cut chunk) decompresses what is present and stops at the cut.
        """
        f = str(st.path)
        try:
            if e - s < 28 + 4:
                raise ValueError("chunk header cut")
            _t0, _t1, usize, crc = _CHUNK_HDR.unpack_from(mm, s)
            comp, p = _string(mm, s + 28, e)
            if comp not in _COMPRESSIONS:
                raise ValueError(f"unknown compression {comp!r}")
            if p + 8 > e:
                raise ValueError("chunk records length cut")
            (rlen,) = _U64.unpack_from(mm, p)
            p += 8
        except (ValueError, struct.error, UnicodeDecodeError) as exc:
            raise _Damage("truncated" if partial else "corrupt", rec, f"chunk header unreadable ({exc})") from None
        if not partial and p + rlen != e:
            raise _Damage("corrupt", rec, f"chunk records length {rlen} does not fill the chunk record")
        avail = mm[p: min(p + rlen, e)]
        try:
            data = _decompress(avail, comp, None if partial else usize)
        except Exception as exc:  # noqa: BLE001 - any decompressor failure
            raise _Damage("corrupt", rec, f"{comp} chunk does not decompress ({exc})") from None
        finally:
            del avail
        if not partial:
            if len(data) != usize:
                raise _Damage("corrupt", rec, f"chunk decompresses to {len(data)} bytes, header says {usize}")
            if crc and zlib.crc32(data) != crc:
                raise _Damage("corrupt", rec, "chunk CRC mismatch: its messages are not trustworthy, skipped")
        elif len(data) > usize:
            data = data[:usize]
        base = p if comp == "" else None  # file offset of the decompressed data, when identical

        def where(q: int) -> tuple[int, str]:
            return (base + q, f"byte {base + q}") if base is not None else (rec, f"decompressed offset {q}")

        pending: list[tuple[int, int, int, Any, int]] = []  # log time, seq, cid, view, offset
        damage: _Damage | None = None
        q = 0
        buf = memoryview(data)
        while q < len(buf):
            if len(buf) - q < 9:
                off, txt = where(q)
                damage = _Damage("truncated" if partial else "corrupt", off, f"record header cut at chunk {txt}")
                break
            op = buf[q]
            (n,) = _U64.unpack_from(buf, q + 1)
            a, b = q + 9, q + 9 + n
            if op not in _OPS:
                off, txt = where(q)
                damage = _Damage("corrupt", off, f"invalid record opcode 0x{op:02x} at chunk {txt} "
                                 f"(chunk at byte {rec}); rest of the chunk skipped")
                break
            if b > len(buf):
                off, txt = where(q)
                kind = "truncated" if partial else "corrupt"
                damage = _Damage(kind, off, f"{_OPS[op]} record at chunk {txt} needs {n} bytes, {len(buf) - a} "
                                 f"present (chunk at byte {rec}); rest of the chunk skipped")
                break
            try:
                if op == 0x03:
                    sid, name = _parse_schema(buf, a, b)
                    st.schemas[sid] = name
                elif op == 0x04:
                    cid, sid, topic, meta = _parse_channel(buf, a, b)
                    if cid not in st.channels:
                        st.channels[cid] = (topic, st.schemas.get(sid, ""), _qos_of(meta))
                elif op == 0x05:
                    if n < 22:
                        raise ValueError(f"message record length {n} < 22")
                    cid, seq, log_time, _pub = _MSG_HDR.unpack_from(buf, a)
                    if cid not in st.channels:
                        raise ValueError(f"message on unknown channel id {cid}")
                    pending.append((log_time, len(pending), cid, buf[a + 22: b], where(q)[0]))
            except (ValueError, struct.error, UnicodeDecodeError) as exc:
                off, txt = where(q)
                damage = _Damage("corrupt", off, f"{_OPS[op]} record at chunk {txt}: {exc} (chunk at byte {rec}); "
                                 f"rest of the chunk skipped")
                break
            q = b
        pending.sort(key=lambda x: (x[0], x[1]))
        for log_time, _k, cid, view, off in pending:
            m = emit(cid, log_time, view, off)
            if m is not None:
                yield m
        if damage is not None:
            if partial:
                raise damage
            issues.append(BagIssue(f, damage.offset, state["index"], damage.kind, damage.detail))

    @staticmethod
    def _resync(mm: Any, st: _FileState, pos: int, end: int) -> int:
        """Offset of the next intact-looking chunk record after ``pos`` (0 = none)."""
        for off in st.chunk_offsets:
            if off > pos:
                return off
        q = pos + 1
        while True:
            q = mm.find(b"\x06", q, end)
            if q < 0 or q + 9 + 40 > end:
                return 0
            try:
                (n,) = _U64.unpack_from(mm, q + 1)
                if q + 9 + n <= end and n >= 40:
                    (clen,) = _U32.unpack_from(mm, q + 9 + 28)
                    if clen <= 4:
                        comp = bytes(mm[q + 9 + 32: q + 9 + 32 + clen]).decode("ascii")
                        (rlen,) = _U64.unpack_from(mm, q + 9 + 32 + clen)
                        if comp in _COMPRESSIONS and 28 + 4 + clen + 8 + rlen == n:
                            return q
            except (struct.error, UnicodeDecodeError):
                pass
            q += 1


def read_messages(path: str | Path, topics: Iterable[str] | None = None, *, strict: bool = True) -> list[BagMessage]:
    """All intact messages of a bag (list); ``strict`` raises :class:`BagError` listing the issues."""
    reader = BagReader(path)
    out = list(reader.messages(topics))
    if strict and reader.issues:
        raise BagError("bag is damaged:\n  " + "\n  ".join(str(i) for i in reader.issues))
    return out


# --------------------------------------------------------------------------- writer
