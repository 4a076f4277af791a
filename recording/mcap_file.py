"""Writes :class:`Write` records to an MCAP file.

Schemas and channels are registered on first use. The file is chunked
(``chunk_size`` bytes before compression, each chunk carrying the schemas
and channels its messages use), and :meth:`McapSink.flush` closes the chunk
in progress and hands it to the operating system: whatever was flushed
survives a ``kill -9`` of the recorder, readable with a non-seeking reader
(:func:`read_messages`), though the file then has no summary or footer.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from common.keys import DEFAULT_NAMESPACE, Keys

COMPRESSIONS = {"lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD, "none": CompressionType.NONE}
DEFAULT_CHUNK_BYTES = 1 << 20  # 1 MiB: one or two raw 448x448 frames per chunk
PROFILE = ""  # no MCAP profile: a mix of protobuf, JSON and msgpack channels
LIBRARY = "dual-expert-landing services.recorder"
FRAME_SUFFIX = Keys(DEFAULT_NAMESPACE).frame[len(DEFAULT_NAMESPACE):]  # "/sim/frame"


@dataclass(frozen=True)
class Write:
    """One MCAP message: its channel (topic, encoding, schema) and its record."""

    topic: str
    encoding: str  # "protobuf" (schema: a protobuf message class), "json" or "msgpack" (a JsonSchema)
    schema: Any
    data: bytes
    log_time_ns: int
    publish_time_ns: int
    sequence: int = 0


class McapSink:
    """An MCAP file being written; ``close()`` adds the summary and footer."""

    def __init__(self, path: str | os.PathLike, compression: str = "lz4", chunk_size: int = DEFAULT_CHUNK_BYTES,
                 metadata: dict[str, str] | None = None):
        self.path = Path(path)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=COMPRESSIONS[compression])
        self._writer.start(profile=PROFILE, library=LIBRARY)
        if metadata:
            self._writer.add_metadata("recording", metadata)
        self._schemas: dict[tuple[str, str], int] = {}
        self._channels: dict[str, tuple[int, str, int]] = {}  # topic -> (channel id, encoding, schema id)
        self.messages = 0
        self._closed = False

    def _schema_id(self, w: Write) -> int:
        if w.encoding == "protobuf":
            name, encoding = w.schema.DESCRIPTOR.full_name, "protobuf"
        else:
            name, encoding = w.schema.name, "jsonschema"
        if (name, encoding) not in self._schemas:
            if encoding == "protobuf":
                data = build_file_descriptor_set(w.schema).SerializeToString()
            else:
                data = w.schema.text.encode()
            self._schemas[(name, encoding)] = self._writer.register_schema(name, encoding, data)
        return self._schemas[(name, encoding)]

    def write(self, w: Write) -> None:
        schema_id = self._schema_id(w)
        if w.topic not in self._channels:
            cid = self._writer.register_channel(w.topic, w.encoding, schema_id)
            self._channels[w.topic] = (cid, w.encoding, schema_id)
        cid, encoding, sid = self._channels[w.topic]
        if (encoding, sid) != (w.encoding, schema_id):
            raise ValueError(f"topic {w.topic}: {w.encoding} with schema {sid} after {encoding}")  # a bug in the core
        self._writer.add_message(cid, log_time=w.log_time_ns, data=w.data, publish_time=w.publish_time_ns,
                                 sequence=w.sequence)
        self.messages += 1

    def flush(self) -> None:
        """Close the chunk in progress and pass it to the OS (survives a kill of this process)."""
        self._writer.flush()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._writer.finish()
            self._file.close()


def read_messages(path: str | os.PathLike) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """Every message of a file in file order, also of one cut short (a killed
    recorder): reading stops at the first incomplete record."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    yield schemas.get(channels[record.channel_id].schema_id), channels[record.channel_id], record
        except (McapError, EOFError):  # the tail of a file whose writer died
            return


def recorded_namespace(path: str | os.PathLike) -> str:
    """The namespace of a recording: that of its first raw sim frame channel."""
    for _, channel, _ in read_messages(path):
        if channel.topic.endswith(FRAME_SUFFIX) and channel.message_encoding == "msgpack":
            return channel.topic[:-len(FRAME_SUFFIX)]
    raise SystemExit(f"{path}: no raw frame channel (*{FRAME_SUFFIX}): not a services.recorder file?")
