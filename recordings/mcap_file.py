"""Writing and reading the project's MCAP files, with a bound on what a crash can lose.

The ``mcap`` Writer keeps the open chunk in memory until it is full; a killed writer loses
that chunk and the whole summary. :class:`RecordingWriter` closes the open chunk and flushes
it to the file at least every ``flush_interval_s`` (default 0.5 s; ``fsync`` as well, so a
power cut loses no more than a kill does). Each closed chunk is self-contained (compressed,
with its CRC and message indexes), so a torn file is readable up to its last whole chunk:
:func:`read_records` reads such a file sequentially and :func:`recover` rewrites it with a
fresh summary and index.

Channels are registered on first use: ``channel(topic, schema)`` with a :class:`Schema`,
then ``write(channel_id, log_time_ns, publish_time_ns, data)``.
"""

from __future__ import annotations

import json
import os
import struct
import time
from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Message, Metadata
from mcap.records import Schema as McapSchema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

PROFILE = "cbf-fleet"  # the MCAP profile field: this project's channel and metadata conventions


@dataclass(frozen=True)
class Schema:
    name: str
    encoding: str  # "jsonschema" for JSON channels
    data: bytes
    message_encoding: str  # "json", or "mavlink2" for raw frames

    @staticmethod
    def json(name: str, schema: dict) -> Schema:
        return Schema(name, "jsonschema", json.dumps(schema, sort_keys=True).encode(), "json")


class RecordingWriter:
    """An MCAP file that is always readable up to about ``flush_interval_s`` ago."""

    def __init__(self, path: str | Path, *, flush_interval_s: float = 0.5, fsync: bool = True, chunk_size=1 << 20):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("wb")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="cbf-fleet recordings")
        self._schemas: dict[Schema, int] = {}
        self._channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self.flush_interval_s = flush_interval_s
        self._fsync = fsync
        self._last_flush = time.monotonic()
        self._pending = 0
        self.closed = False

    def channel(self, topic: str, schema: Schema, metadata: dict[str, str] | None = None) -> int:
        cid = self._channels.get(topic)
        if cid is not None:
            return cid
        sid = self._schemas.get(schema)
        if sid is None:
            sid = self._writer.register_schema(schema.name, schema.encoding, schema.data)
            self._schemas[schema] = sid
        cid = self._writer.register_channel(topic, schema.message_encoding, sid, metadata or {})
        self._channels[topic] = cid
        self.counts[topic] = 0
        return cid

    def write(self, topic: str, schema: Schema, log_time_ns: int, publish_time_ns: int, data: bytes) -> None:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self.channel(topic, schema)
        self._writer.add_message(cid, log_time=log_time_ns, data=data, publish_time=publish_time_ns)
        self.counts[topic] += 1
        self._pending += 1

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})

    def attachment(self, name: str, data: bytes, media_type: str = "text/plain") -> None:
        now = time.time_ns()
        self._writer.add_attachment(now, now, name, media_type, data)

    def maybe_flush(self, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        if self._pending and now - self._last_flush >= self.flush_interval_s:
            self.flush()
            return True
        return False

    def flush(self) -> None:
        self._writer.flush()  # closes the open chunk (mcap >= 1.3)
        if self._fsync:
            os.fsync(self._file.fileno())
        self._last_flush = time.monotonic()
        self._pending = 0

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self._writer.finish()
        self._file.flush()
        if self._fsync:
            os.fsync(self._file.fileno())
        self._file.close()


class TornFile(RuntimeError):
    """The file has no summary (the writer was killed); ``fleet recordings recover`` rebuilds it."""


def has_summary(path: str | Path) -> bool:
    with open(path, "rb") as f:
        try:
            return make_reader(f).get_summary() is not None
        except (McapError, ValueError, EOFError, OSError):
            return False


def read_records(path: str | Path):
    """Every record of a file in order, stopping quietly at a torn end.

    Yields ``(schemas, channels, record)`` with the schema and channel tables as seen so far.
    The reading stops at the first record that cannot be read whole (CRC checked per chunk).
    """
    schemas: dict[int, McapSchema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        reader = StreamReader(f, validate_crcs=True)
        try:
            for record in reader.records:
                if isinstance(record, McapSchema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                yield schemas, channels, record
        except (McapError, ValueError, EOFError, struct.error):
            return  # the torn end: everything before it has been yielded


def iter_messages(path: str | Path, *, allow_torn: bool = True):
    """``(channel, schema, message)`` for every message, in file order (log-time order per channel).

    A file with a summary is read through its index; a torn file sequentially up to its last
    whole chunk when ``allow_torn``, else :class:`TornFile`.
    """
    if not has_summary(path):
        if not allow_torn:
            raise TornFile(f"{path}: no summary (was the recorder killed?); run `fleet recordings recover {path}`")
        for schemas, channels, record in read_records(path):
            if isinstance(record, Message):
                channel = channels[record.channel_id]
                yield channel, schemas.get(channel.schema_id), record
        return
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            yield channel, schema, message


_RECORD = struct.Struct("<BQ")
_MESSAGE = struct.Struct("<HIQQ")
_OP_MESSAGE = 0x05


def iter_payloads(path: str | Path, want):
    """``(topic, log_time, publish_time, data)`` of the messages on topics where ``want(topic)``.

    The fast path for readers that need a few channels of a large file (the replay needs
    states and diagnostics, a tenth of a recording): chunks are decompressed and scanned
    with ``struct`` without building a record object per message, which the ``mcap``
    reader does for every message of every chunk. A torn file falls back to
    :func:`iter_messages`.
    """
    if not has_summary(path):
        for channel, _schema, message in iter_messages(path):
            if want(channel.topic):
                yield channel.topic, message.log_time, message.publish_time, message.data
        return
    import zstandard

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        wanted = {cid: ch.topic for cid, ch in summary.channels.items() if want(ch.topic)}
        if not wanted:
            return
        for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            if not wanted.keys() & index.message_index_offsets.keys():
                continue  # the chunk index says none of our channels is in this chunk
            f.seek(index.chunk_start_offset + 1 + 8)
            header = f.read(8 + 8 + 8 + 4)
            _start, _end, size, _crc = struct.unpack("<QQQI", header)
            (clen,) = struct.unpack("<I", f.read(4))
            compression = f.read(clen).decode()
            (dlen,) = struct.unpack("<Q", f.read(8))
            data = f.read(dlen)
            if compression == "zstd":
                data = zstandard.decompress(data, size)
            elif compression:
                raise ValueError(f"{path}: chunk compression {compression!r} not handled by the fast reader")
            view = memoryview(data)
            pos, end = 0, len(data)
            while pos < end:
                op, length = _RECORD.unpack_from(view, pos)
                pos += 9
                if op == _OP_MESSAGE:
                    cid, _seq, log_time, publish_time = _MESSAGE.unpack_from(view, pos)
                    topic = wanted.get(cid)
                    if topic is not None:
                        yield topic, log_time, publish_time, bytes(view[pos + 22 : pos + length])
                pos += length


def message_count(path: str | Path) -> int:
    """From the summary's statistics when there is one, else by reading the file."""
    if has_summary(path):
        with open(path, "rb") as f:
            stats = make_reader(f).get_summary().statistics
            if stats is not None:
                return stats.message_count
    return sum(1 for _ in iter_messages(path))


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """Every metadata record by name (a torn file: those written before the tear)."""
    out: dict[str, dict[str, str]] = {}
    if has_summary(path):
        with open(path, "rb") as f:
            for record in make_reader(f).iter_metadata():
                out[record.name] = dict(record.metadata)
        return out
    for _, _, record in read_records(path):
        if isinstance(record, Metadata):
            out[record.name] = dict(record.metadata)
    return out


def recover(path: str | Path, out: str | Path | None = None) -> dict:
    """Rewrite a (torn) file with every whole message and a fresh summary; returns counts.

    ``out`` defaults to ``<name>.recovered.mcap`` beside the input; the input is never touched.
    """
    path = Path(path)
    out = Path(out) if out is not None else path.with_suffix(".recovered.mcap")
    if out.resolve() == path.resolve():
        raise ValueError("recover writes a new file; give an output path other than the input")
    messages = 0
    writer = Writer(str(out), compression=CompressionType.ZSTD)
    writer.start(profile=PROFILE, library="cbf-fleet recordings (recovered)")
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    metadata = attachments = 0
    for schemas, channels, record in read_records(path):
        if isinstance(record, Message):
            channel = channels[record.channel_id]
            if record.channel_id not in channel_ids:
                sid = 0
                if channel.schema_id:
                    if channel.schema_id not in schema_ids:
                        s = schemas[channel.schema_id]
                        schema_ids[channel.schema_id] = writer.register_schema(s.name, s.encoding, s.data)
                    sid = schema_ids[channel.schema_id]
                channel_ids[record.channel_id] = writer.register_channel(
                    channel.topic, channel.message_encoding, sid, dict(channel.metadata)
                )
            writer.add_message(
                channel_ids[record.channel_id],
                log_time=record.log_time,
                data=record.data,
                publish_time=record.publish_time,
                sequence=record.sequence,
            )
            messages += 1
        elif isinstance(record, Metadata):
            writer.add_metadata(record.name, dict(record.metadata))
            metadata += 1
        elif isinstance(record, Attachment):
            writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
            attachments += 1
    writer.finish()
    return {"out": str(out), "messages": messages, "channels": len(channel_ids), "metadata": metadata}
