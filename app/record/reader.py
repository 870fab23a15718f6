"""Reading recordings, whole or cut short.

A file is read front to back (mcap's StreamReader, CRCs checked), never through its summary: a recording
cut by a crash has none, and everything up to the damage is still there. Where the bytes end or stop
making sense, reading stops and says why; every message of every complete chunk before that point comes
out. `info` says what a file holds.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from google.protobuf.message import DecodeError
from google.protobuf.message import Message as ProtoMessage
from mcap.exceptions import EndOfFile
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from app.errors import CellError

MAGIC = b"\x89MCAP0\r\n"
T = TypeVar("T", bound=ProtoMessage)


class RecordingError(CellError):
    """A recording that cannot be used (or written): one line that says which file and why."""


@dataclass(frozen=True)
class Recorded:
    """One message: its topic, schema name, log time (ns), sequence and payload."""

    topic: str
    schema: str
    encoding: str
    log_time: int
    sequence: int
    data: bytes
    path: str = ""  # the file it came from, for the messages that name it

    @property
    def stamp(self) -> float:
        return self.log_time / 1e9

    @property
    def _where(self) -> str:
        return f"{self.path + ': ' if self.path else ''}{self.topic} message {self.sequence} at {self.stamp:.3f} s"

    def json(self) -> Any:
        """The payload as JSON; RecordingError (one line) where it is not: a damaged or foreign file."""
        try:
            return json.loads(self.data)
        except (ValueError, RecursionError) as e:
            raise RecordingError(f"{self._where}: not the JSON "
                                 f"it should be ({type(e).__name__}); the file is damaged or not the cell's") from None

    def proto(self, cls: type[T]) -> T:
        """The payload as the protobuf message cls; RecordingError (one line) where it does not parse."""
        try:
            return cls.FromString(self.data)
        except DecodeError:
            raise RecordingError(f"{self._where}: not the "
                                 f"{cls.DESCRIPTOR.full_name} it should be; the file is damaged or not the "
                                 "cell's") from None

    def malformed(self, e: Exception) -> RecordingError:
        """The error for a payload that parsed but lacks what the cell writes (a key, a type)."""
        return RecordingError(f"{self._where}: not in the form the "
                              f"cell records ({type(e).__name__}: {str(e)[:80]}); the file is damaged or not the "
                              "cell's")


@dataclass
class Recording:
    """A file opened for reading. After `messages()` has run to its end, `closed_cleanly` says whether
    the file had its footer, and `stopped` why reading ended early (empty when it did not)."""

    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    closed_cleanly: bool = False
    stopped: str = ""

    @classmethod
    def open(cls, path: Path | str) -> Recording:
        p = Path(path)
        try:
            with open(p, "rb") as f:
                head = f.read(len(MAGIC))
        except OSError as e:
            raise RecordingError(f"{p}: {e.strerror}") from None
        if head != MAGIC:
            what = "empty" if not head else "no MCAP magic at the start"
            raise RecordingError(f"{p}: not an MCAP recording ({what})")
        return cls(p)

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[Recorded]:
        """Every message in file order (of the given topics), up to the end or the first damage."""
        wanted = None if topics is None else set(topics)
        self.closed_cleanly, self.stopped = False, ""
        with open(self.path, "rb") as f:
            reader = StreamReader(f, validate_crcs=True, record_size_limit=2**30)
            good = 0  # where the last whole record ended: the readable part
            try:
                for rec in reader.records:
                    good = f.tell()
                    if isinstance(rec, Message):
                        ch = self.channels.get(rec.channel_id)
                        if ch is None or (wanted is not None and ch.topic not in wanted):
                            continue
                        sc = self.schemas.get(ch.schema_id)
                        yield Recorded(ch.topic, sc.name if sc else "", ch.message_encoding, rec.log_time,
                                       rec.sequence, rec.data, str(self.path))
                    elif isinstance(rec, Channel):
                        self.channels[rec.id] = rec
                    elif isinstance(rec, Schema):
                        self.schemas[rec.id] = rec
                    elif isinstance(rec, Metadata):
                        self.metadata[rec.name] = dict(rec.metadata)
                    elif isinstance(rec, Attachment):
                        self.attachments[rec.name] = rec.data
                    elif isinstance(rec, Footer):
                        self.closed_cleanly = True
            except EndOfFile:
                self.stopped = (f"cut short: readable up to byte {good} of {self.path.stat().st_size}; the chunk "
                                "being written then is lost")
            except Exception as e:  # noqa: BLE001 - any damage ends the readable part; what came before stays
                why = str(e).splitlines()[0] if str(e) else ""
                self.stopped = (f"unreadable after byte {good} of {self.path.stat().st_size}: readable up to byte "
                                f"{good} ({type(e).__name__}: {why})")
            else:
                end = f.tell()
                extra = self.path.stat().st_size - end
                if extra > 0:  # other MCAP readers refuse such a file: it is not clean
                    self.stopped = f"{extra} bytes after the closing magic at byte {end}: not a clean MCAP file"
            if self.closed_cleanly and self.stopped:
                self.closed_cleanly = False


@dataclass
class TopicInfo:
    schema: str
    encoding: str
    count: int = 0
    first: float = float("inf")
    last: float = float("-inf")


def info(path: Path | str) -> dict[str, Any]:
    """What a file holds: topics (schema, count, time span), the whole span, whether it was closed
    cleanly, metadata, attachments and the recorder's counts. RecordingError if it is no MCAP file."""
    rec = Recording.open(path)
    per: dict[str, TopicInfo] = {}
    stats: dict[str, Any] = {}
    for m in rec.messages():
        t = per.get(m.topic)
        if t is None:
            t = per[m.topic] = TopicInfo(m.schema, m.encoding)
        t.count += 1
        t.first, t.last = min(t.first, m.stamp), max(t.last, m.stamp)
        if m.topic == "/recorder/stats":
            stats = m.json()
    if "recorder" in rec.metadata:
        stats = {k: int(v) for k, v in rec.metadata["recorder"].items()}
    start = min((t.first for t in per.values()), default=None)
    end = max((t.last for t in per.values()), default=None)
    return {
        "file": str(rec.path),
        "bytes": rec.path.stat().st_size,
        "closed_cleanly": rec.closed_cleanly,
        "stopped": rec.stopped,
        "start_s": start,
        "end_s": end,
        "duration_s": None if start is None else end - start,
        "messages": sum(t.count for t in per.values()),
        "topics": {k: {"schema": t.schema, "encoding": t.encoding, "count": t.count, "first_s": t.first,
                       "last_s": t.last} for k, t in sorted(per.items())},
        "metadata": rec.metadata,
        "attachments": {k: len(v) for k, v in rec.attachments.items()},
        "recorder": stats,
    }


def format_info(d: dict[str, Any]) -> str:
    lines = [d["file"] + f" ({d['bytes'] / 2**20:.1f} MiB)"]
    if d["closed_cleanly"]:
        lines.append("closed cleanly")
    else:
        lines.append("NOT closed cleanly: " + (d["stopped"] or "no footer (the recorder did not finish it)")
                     + "; everything before that is readable")
    if d["start_s"] is None:
        lines.append("no messages")
    else:
        lines.append(f"time span {d['start_s']:.3f} – {d['end_s']:.3f} s ({d['duration_s']:.3f} s), "
                     f"{d['messages']} messages")
    width = max((len(k) for k in d["topics"]), default=5)
    for k, t in d["topics"].items():
        lines.append(f"  {k:<{width}}  {t['count']:>7}  {t['schema']} ({t['encoding']})")
    if d["attachments"]:
        lines.append("attachments: " + ", ".join(f"{k} ({n} B)" for k, n in d["attachments"].items()))
    for name, kv in d["metadata"].items():
        if name != "recorder":
            lines.append(f"{name}: " + ", ".join(f"{k}={v}" for k, v in kv.items()))
    if d["recorder"]:
        r = d["recorder"]
        lines.append(f"recorder: {counted(r.get('frames_written', 0), 'frame')} written, {r.get('frames_dropped', 0)} "
                     f"dropped, {r.get('joints_dropped', 0)} joint samples dropped")
    return "\n".join(lines)


def counted(count: int, what: str) -> str:
    """'1 frame', '2 frames'."""
    return f"{count} {what}{'' if count == 1 else 's'}"
