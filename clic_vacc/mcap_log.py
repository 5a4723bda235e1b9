"""MCAP logs in the exact layout rosbag2's MCAP storage plugin (Jazzy) writes.

Pure Python over the ``mcap`` package: no ROS import, so the simulator core,
offline analysis and tests can read and write logs without a ROS install.
The ROS side (message definitions, type hashes, QoS conversion) lives in
``clic_vacc_nodes.ros_schema``; this module only takes their results as
strings and dicts.

What a file contains (see docs/mcap_format.md for the full description):

* Header: profile ``ros2``.
* One Schema per message type: name ``pkg/msg/Type``, encoding ``ros2msg``,
  data = the full concatenated ``.msg`` definition text.
* One Channel per topic: message encoding ``cdr``, metadata
  ``offered_qos_profiles`` (YAML list, rosbag2 metadata version 9 style) and
  ``topic_type_hash`` (``RIHS01_...``).
* Messages: CDR bytes exactly as rclpy's ``serialize_message`` / a raw
  subscription produce them, log_time = receive time, publish_time = send
  time, both in ns.
* Metadata records named ``rosbag2`` holding ``serialized_metadata`` (the
  rosbag2 BagMetadata YAML, version 9, ``ros_distro: jazzy``): one at the
  start, the complete one at close (rosbag2 does the same; the last wins).
* On close: DataEnd and a summary section with repeated schemas/channels,
  Statistics, chunk indexes, message indexes (after every chunk), metadata
  index and summary offsets, so ``ros2 bag info/play`` read a bare ``.mcap``.

Crash behaviour: data is written in chunks; every finished chunk goes to the
OS at once (unbuffered file), and a chunk is finished when it reaches
``chunk_size`` bytes *or* when ``flush_interval_s`` has passed since the last
flush, so a killed process loses at most about one flush interval.
``read_log`` reads such a truncated file up to its last complete chunk.
"""
from __future__ import annotations

import logging
import contextlib
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Iterable, Iterator, NamedTuple, Optional, Sequence, Union

import yaml
from mcap.exceptions import EndOfFile, InvalidMagic
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import LIBRARY_IDENTIFIER as _MCAP_LIBRARY
from mcap.writer import CompressionType, Writer

__all__ = [
    "ROS_DISTRO",
    "SCHEMA_ENCODING",
    "MESSAGE_ENCODING",
    "PROFILE",
    "ROSBAG2_METADATA_VERSION",
    "DEFAULT_CHUNK_SIZE",
    "DEFAULT_FLUSH_INTERVAL_S",
    "Ros2McapWriter",
    "LogMessage",
    "LogSummary",
    "TopicSummary",
    "qos_profiles_yaml",
    "read_log",
    "read_rosbag2_metadata",
    "log_summary",
]

_log = logging.getLogger(__name__)

PROFILE = "ros2"
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
ROS_DISTRO = "jazzy"
# rosbag2 Jazzy writes BagMetadata version 9: QoS policies as strings
# ("keep_last", "reliable", ...) instead of the integers of version <= 8.
# Readers pick the QoS parser from this number, so it must match the format.
ROSBAG2_METADATA_VERSION = 9
ROSBAG2_METADATA_NAME = "rosbag2"
LIBRARY = f"clic_vacc.mcap_log; {_MCAP_LIBRARY}"

# Same as the mcap C++ writer default that rosbag2 uses (768 KiB uncompressed).
DEFAULT_CHUNK_SIZE = 768 * 1024
DEFAULT_FLUSH_INTERVAL_S = 1.0

_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
    "": CompressionType.NONE,
}


def qos_profiles_yaml(profiles: Sequence[dict]) -> str:
    """The ``offered_qos_profiles`` channel-metadata string for a list of QoS dicts.

    Each dict has rosbag2's keys in rosbag2's order (see
    ``clic_vacc_nodes.ros_schema.qos_to_dict``)::

        - history: keep_last
          depth: 10
          reliability: reliable
          durability: volatile
          deadline:
            sec: 9223372036
            nsec: 854775807
          ...
          avoid_ros_namespace_conventions: false

    rosbag2 produces this with yaml-cpp's ``YAML::Dump`` (block style, no
    trailing newline); an empty list dumps as ``[]``.
    """
    profiles = [dict(p) for p in profiles]
    if not profiles:
        return "[]"
    # sort_keys=False keeps rosbag2's key order; block style like yaml-cpp.
    return yaml.safe_dump(profiles, sort_keys=False, default_flow_style=False).rstrip("\n")


_DEFERRED_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def _signals_deferred():
    """Run the Python handlers of SIGINT/SIGTERM only after a record is written.

    Python raises KeyboardInterrupt (or runs a SIGTERM handler) at any bytecode
    boundary of the main thread; inside mcap's writer that can leave a chunk on
    disk without its index, or a summary with stale offsets. While a record is
    written the handlers are swapped for one that only notes the signal, and the
    real handlers run right after. Masking the signal would not do: with other
    threads alive the kernel delivers it to one of them and Python still runs the
    handler in the main thread. Other threads never run signal handlers.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending = []
    saved = {}
    for sig in _DEFERRED_SIGNALS:
        handler = signal.getsignal(sig)
        if callable(handler):  # SIG_DFL/SIG_IGN act in C, never mid-bytecode
            saved[sig] = handler
            signal.signal(sig, lambda signum, frame: pending.append((signum, frame)))
    try:
        yield
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)
        for signum, frame in pending:
            saved[signum](signum, frame)


class _UnbufferedFile:
    """Write-only file without a user-space buffer.

    The mcap Writer hands us whole records (a finished chunk plus its message
    indexes in one call), so skipping Python's buffer costs nothing and means
    every finished chunk is in the OS page cache immediately: a SIGKILL can
    then only lose the chunk still being built.  It is deliberately *not* a
    ``RawIOBase``, which mcap's Writer would wrap in a BufferedWriter again.
    """

    def __init__(self, path: str):
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)

    def write(self, data) -> int:
        view = memoryview(data).cast("B")  # count bytes, whatever the buffer's item size
        total = len(view)
        while view:  # os.write may write less than asked (signals, pipes)
            n = os.write(self._fd, view)
            view = view[n:]
        return total

    def tell(self) -> int:
        # the file's own position, not a running count: a KeyboardInterrupt (SIGINT at
        # shutdown) can land between os.write returning and any bookkeeping, and the
        # summary offsets written by close() must still be exact
        return os.lseek(self._fd, 0, os.SEEK_CUR)

    def flush(self) -> None:
        pass  # nothing buffered here

    def fsync(self) -> None:
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


@dataclass
class _TopicInfo:
    channel_id: int
    type_name: str
    type_hash: str
    qos_profiles: list
    qos_yaml: str
    count: int = 0


class Ros2McapWriter:
    """Write a rosbag2-compatible MCAP file.

    Usage::

        with Ros2McapWriter("run.mcap") as w:
            w.add_topic("/bpm", "std_msgs/msg/Float64MultiArray",
                        definition_text, "RIHS01_...", [qos_dict])
            w.write("/bpm", serialize_message(msg), time.time_ns())

    Thread-safe: one lock guards every call, so ROS callbacks running in a
    multi-threaded executor may write concurrently.

    :param path: output file (created/truncated).
    :param chunk_size: uncompressed bytes after which a chunk is finished.
    :param compression: ``"zstd"`` (default), ``"lz4"`` or ``"none"``.
        rosbag2's own default is uncompressed chunks; every MCAP reader
        (rosbag2, rosbags, mcap, Foxglove) decodes zstd and lz4 chunks.
    :param flush_interval_s: finish the open chunk at least this often (on the
        next ``write`` or ``flush_if_due`` call), bounding what a crash loses.
        ``None`` or ``0`` disables the time-based flush.
    :param fsync: also ``fsync`` after each flush (survives power loss, not
        only a process crash; costs a disk sync per flush).
    :param ros_distro: written into the rosbag2 metadata.
    """

    def __init__(
        self,
        path: Union[str, os.PathLike],
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        compression: str = "zstd",
        flush_interval_s: Optional[float] = DEFAULT_FLUSH_INTERVAL_S,
        fsync: bool = False,
        ros_distro: str = ROS_DISTRO,
        custom_data: Optional[dict] = None,
    ):
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of zstd, lz4, none; got {compression!r}")
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be positive, got {chunk_size}")
        self.path = os.fspath(path)
        self.chunk_size = int(chunk_size)
        self.compression = compression or "none"
        self.flush_interval_s = flush_interval_s or 0.0
        self.fsync = fsync
        self.ros_distro = ros_distro
        self.custom_data = dict(custom_data or {})
        self._lock = threading.RLock()
        self._file = _UnbufferedFile(self.path)
        self._writer = Writer(
            self._file,
            chunk_size=self.chunk_size,
            compression=_COMPRESSION[compression],
        )
        self._topics: dict[str, _TopicInfo] = {}
        self._schemas: dict[tuple, int] = {}
        self._message_count = 0
        self._start_ns: Optional[int] = None
        self._end_ns: Optional[int] = None
        self._unflushed = 0
        self._last_flush = time.monotonic()
        self._closed = False
        self._writer.start(profile=PROFILE, library=LIBRARY)
        # Like rosbag2's SequentialWriter, which calls update_metadata() right
        # after opening and again before closing: readers take the last
        # "rosbag2" record.  The early one also matters after a crash: without
        # any, rosbag2 assumes metadata version 8 (integer QoS enums) and
        # cannot parse the version-9 strings in the channel metadata.
        self._write_rosbag2_metadata()
        self._file.flush()

    # -- context manager -------------------------------------------------
    def __enter__(self) -> "Ros2McapWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- properties ------------------------------------------------------
    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def message_count(self) -> int:
        return self._message_count

    @property
    def topics(self) -> dict[str, str]:
        """topic -> type name of the channels added so far."""
        return {t: info.type_name for t, info in self._topics.items()}

    def topic_count(self, topic: str) -> int:
        return self._topics[topic].count

    # -- writing ---------------------------------------------------------
    def add_topic(
        self,
        topic: str,
        type_name: str,
        definition_text: str,
        type_hash: str,
        qos_profiles: Union[Sequence[dict], str] = (),
        *,
        schema_encoding: str = SCHEMA_ENCODING,
        message_encoding: str = MESSAGE_ENCODING,
    ) -> int:
        """Register a topic; returns its MCAP channel id.

        :param type_name: ``pkg/msg/Type`` (rosbag2 uses this form as schema name).
        :param definition_text: full definition, see
            ``clic_vacc_nodes.ros_schema.message_definition``.
        :param type_hash: ``RIHS01_...`` (stored as ``topic_type_hash``).
        :param qos_profiles: offered QoS of the publishers, as dicts (see
            ``qos_profiles_yaml``) or an already serialized YAML string (to
            copy a channel from another log unchanged).

        Adding the same topic again with the same type returns the existing
        channel; with another type it raises ``ValueError`` (one topic, one
        type, as in rosbag2).
        """
        with self._lock, _signals_deferred():
            self._check_open()
            if topic in self._topics:
                info = self._topics[topic]
                if info.type_name != type_name:
                    raise ValueError(f"topic {topic!r} already logged with type "
                                     f"{info.type_name}, not {type_name}")
                return info.channel_id
            if isinstance(qos_profiles, str):
                qos_yaml = qos_profiles
                qos_list = yaml.safe_load(qos_profiles) or []
            else:
                qos_list = [dict(p) for p in qos_profiles]
                qos_yaml = qos_profiles_yaml(qos_list)
            data = definition_text.encode("utf-8")
            key = (type_name, schema_encoding, data)
            schema_id = self._schemas.get(key)
            if schema_id is None:
                schema_id = self._writer.register_schema(
                    name=type_name, encoding=schema_encoding, data=data)
                self._schemas[key] = schema_id
            channel_id = self._writer.register_channel(
                topic=topic,
                message_encoding=message_encoding,
                schema_id=schema_id,
                # Same two keys, same meaning, as rosbag2_storage_mcap.
                metadata={"offered_qos_profiles": qos_yaml, "topic_type_hash": type_hash or ""},
            )
            self._topics[topic] = _TopicInfo(channel_id, type_name, type_hash or "",
                                             qos_list, qos_yaml)
            return channel_id

    def write(
        self,
        topic: str,
        cdr_bytes: bytes,
        log_time_ns: int,
        publish_time_ns: Optional[int] = None,
        sequence: int = 0,
    ) -> None:
        """Append one serialized message.

        :param log_time_ns: receive time (rosbag2's ``recv_timestamp``).
        :param publish_time_ns: send time; defaults to ``log_time_ns``.
        :param sequence: MCAP sequence number (uint32; 0 = unknown).
        """
        with self._lock, _signals_deferred():
            self._check_open()
            info = self._topics.get(topic)
            if info is None:
                raise KeyError(f"topic {topic!r} was not added with add_topic()")
            log_time_ns = int(log_time_ns)
            if log_time_ns < 0:
                raise ValueError(f"log_time_ns must be >= 0, got {log_time_ns}")
            publish_time_ns = log_time_ns if publish_time_ns is None else int(publish_time_ns)
            self._writer.add_message(
                channel_id=info.channel_id,
                log_time=log_time_ns,
                data=bytes(cdr_bytes),
                publish_time=publish_time_ns,
                sequence=int(sequence) & 0xFFFFFFFF,
            )
            info.count += 1
            self._message_count += 1
            self._unflushed += 1
            if self._start_ns is None or log_time_ns < self._start_ns:
                self._start_ns = log_time_ns
            if self._end_ns is None or log_time_ns > self._end_ns:
                self._end_ns = log_time_ns
            self._flush_if_due_locked()

    def flush_if_due(self) -> bool:
        """Finish the open chunk if ``flush_interval_s`` has passed; True if flushed.

        Call it from a timer when messages may stop arriving, so the last ones
        do not wait in memory for the next message.
        """
        with self._lock, _signals_deferred():
            if self._closed:
                return False
            return self._flush_if_due_locked()

    def flush(self) -> None:
        """Finish the open chunk now and hand everything to the OS."""
        with self._lock, _signals_deferred():
            self._check_open()
            self._flush_locked()

    def close(self) -> None:
        """Write the final rosbag2 metadata and the summary, close the file.

        Idempotent; also called by ``__exit__`` and on garbage collection.
        """
        with self._lock, _signals_deferred():
            if self._closed:
                return
            self._closed = True
            try:
                self._write_rosbag2_metadata()
                self._writer.finish()
                if self.fsync:
                    self._file.fsync()
            finally:
                self._file.close()

    def __del__(self):
        # Best effort only: a writer dropped without close() still gets a
        # summary.  Explicit close() (or the context manager) is the contract.
        try:
            if not self._closed:
                self.close()
        except Exception:
            pass

    # -- internals -------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"MCAP log {self.path} is closed")

    def _flush_if_due_locked(self) -> bool:
        if (self.flush_interval_s > 0 and self._unflushed
                and time.monotonic() - self._last_flush >= self.flush_interval_s):
            self._flush_locked()
            return True
        return False

    def _flush_locked(self) -> None:
        self._writer.flush()  # finishes the chunk (if it has messages) + indexes
        if self.fsync:
            self._file.fsync()
        self._unflushed = 0
        self._last_flush = time.monotonic()

    def _write_rosbag2_metadata(self) -> None:
        self._writer.add_metadata(
            ROSBAG2_METADATA_NAME,
            {"serialized_metadata": self._serialized_metadata()},
        )

    def _serialized_metadata(self) -> str:
        """rosbag2 ``BagMetadata`` YAML (version 9), as rosbag2's
        ``update_metadata`` stores it in the ``rosbag2`` metadata record."""
        start = self._start_ns or 0
        duration = (self._end_ns - self._start_ns) if self._message_count else 0
        name = os.path.basename(self.path)
        meta = {
            "version": ROSBAG2_METADATA_VERSION,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": self._message_count,
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": topic,
                        "type": info.type_name,
                        "serialization_format": MESSAGE_ENCODING,
                        # version 9: a YAML sequence here (the channel metadata
                        # holds the same list as a string).
                        "offered_qos_profiles": info.qos_profiles,
                        "type_description_hash": info.type_hash,
                    },
                    "message_count": info.count,
                }
                for topic, info in self._topics.items()
            ],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [name],
            "files": [{
                "path": name,
                "starting_time": {"nanoseconds_since_epoch": start},
                "duration": {"nanoseconds": duration},
                "message_count": self._message_count,
            }],
            "custom_data": dict(self.custom_data) or None,
            "ros_distro": self.ros_distro,
        }
        return yaml.safe_dump(meta, sort_keys=False, default_flow_style=False)


# ---------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------


class LogMessage(NamedTuple):
    """One message of a log, as ``read_log`` yields it."""

    topic: str
    type_name: str
    data: bytes
    log_time_ns: int
    channel_metadata: dict


class _ExactReads:
    """File wrapper whose ``read(n)`` returns exactly n bytes or raises EndOfFile.

    mcap's StreamReader only notices the end of the file when a read returns
    nothing; a record cut by a crash would otherwise be parsed from a short
    buffer.  With this wrapper a partial record always ends the scan cleanly,
    and the complete records before it are kept.
    """

    def __init__(self, fh):
        self._fh = fh
        self.offset = 0

    def read(self, n: int = -1) -> bytes:
        data = self._fh.read(n)
        if n is not None and n >= 0 and len(data) < n:
            raise EndOfFile()
        self.offset += len(data)
        return data


@dataclass
class _ScanResult:
    complete: bool = False            # Footer reached
    error: Optional[str] = None       # why the scan stopped early
    good_offset: int = 0              # bytes of the file read successfully
    chunks: int = 0                   # complete, CRC-valid chunks read
    messages: int = 0                 # messages yielded by read_log


def _scan_records(path: str, result: _ScanResult) -> Iterator[Any]:
    """Every record of the file in order (chunks opened up), stopping quietly
    at the first unreadable one (truncated or corrupted)."""
    with open(path, "rb") as fh:
        src = _ExactReads(fh)
        # Chunks are opened here rather than by StreamReader so they can be
        # counted; validate_crc: a chunk torn by a crash but long enough to
        # parse must not yield garbage, its CRC no longer matches.
        records = StreamReader(src, emit_chunks=True).records
        while True:
            try:
                record = next(records)
                inner = (breakup_chunk(record, validate_crc=True)
                         if isinstance(record, Chunk) else None)
            except StopIteration:
                return
            except InvalidMagic:
                raise  # not an MCAP file at all (a truncated one still has its magic)
            except Exception as exc:  # any damage: keep what was read so far
                result.error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
                return
            result.good_offset = src.offset
            if inner is not None:
                result.chunks += 1
                yield from inner
                continue
            if isinstance(record, Footer):
                result.complete = True
            yield record


def read_log(
    path: Union[str, os.PathLike],
    topics: Optional[Iterable[str]] = None,
) -> Iterator[LogMessage]:
    """Yield ``(topic, type_name, cdr_bytes, log_time_ns, channel_metadata)``
    for every message, in file order (= receive order for our writer).

    Works on complete files and on files cut short by a crash: messages of all
    complete chunks are yielded, then a warning is logged naming the offset
    where reading stopped.  Reads sequentially and never uses the summary, so
    a missing or damaged summary does not matter.  Raises
    ``mcap.exceptions.InvalidMagic`` if the file is not MCAP at all.
    """
    path = os.fspath(path)
    wanted = None if topics is None else set(topics)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    result = _ScanResult()
    records = _scan_records(path, result)
    try:
        yield from _messages(records, wanted, schemas, channels, result)
    finally:
        records.close()  # closes the file now, also when the caller stops early
    if result.error is not None:
        _log.warning("%s is truncated or damaged (%s); recovered %d messages "
                     "from its first %d bytes", path, result.error, result.messages,
                     result.good_offset)


def _messages(records, wanted, schemas, channels, result) -> Iterator[LogMessage]:
    for record in records:
        if isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None:
                continue  # spec forbids this; skip rather than guess
            if wanted is not None and channel.topic not in wanted:
                continue
            schema = schemas.get(channel.schema_id)
            result.messages += 1
            yield LogMessage(channel.topic, schema.name if schema else "",
                             record.data, record.log_time, dict(channel.metadata))
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, DataEnd):
            return  # the summary section repeats records but has no messages


def read_log_definitions(path: Union[str, os.PathLike]) -> dict[str, bytes]:
    """``{type_name: full ros2msg definition}`` of every schema in the log, found
    by the same sequential scan as ``read_log`` (so also in a cut-off file);
    with them a reader decodes CDR without ROS (e.g. mcap_ros2's decoder)."""
    result = _ScanResult()
    records = _scan_records(os.fspath(path), result)
    out: dict[str, bytes] = {}
    try:
        for record in records:
            if isinstance(record, Schema):
                out[record.name] = record.data
            elif isinstance(record, DataEnd):
                break
    finally:
        records.close()
    return out


def read_rosbag2_metadata(path: Union[str, os.PathLike]) -> Optional[dict]:
    """The last ``rosbag2`` metadata record's ``serialized_metadata``, parsed.

    None if the file has none (e.g. not written by rosbag2 or by us).
    """
    path = os.fspath(path)
    last = None
    try:  # complete file: the metadata index points at the records
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            if reader.get_summary() is not None:
                for meta in reader.iter_metadata():
                    text = meta.metadata.get("serialized_metadata")
                    if meta.name == ROSBAG2_METADATA_NAME and text:
                        last = yaml.safe_load(text)
                return last
    except Exception:
        pass  # no readable summary: scan
    for record in _scan_records(path, _ScanResult()):
        if isinstance(record, Metadata) and record.name == ROSBAG2_METADATA_NAME:
            text = record.metadata.get("serialized_metadata")
            if text:
                last = yaml.safe_load(text)
    return last


@dataclass
class TopicSummary:
    type_name: str
    message_count: int
    channel_metadata: dict = field(default_factory=dict)


@dataclass
class LogSummary:
    """What ``ros2 bag info`` shows, from the Statistics record when present."""

    path: str
    complete: bool            # summary section present and readable
    profile: str
    library: str
    message_count: int
    start_ns: Optional[int]
    end_ns: Optional[int]
    chunk_count: int
    topics: dict[str, TopicSummary]
    ros_distro: Optional[str] = None

    @property
    def duration_ns(self) -> int:
        if self.start_ns is None or self.end_ns is None:
            return 0
        return self.end_ns - self.start_ns


def log_summary(path: Union[str, os.PathLike]) -> LogSummary:
    """Topics, per-topic counts and start/end times of a log.

    For a complete file this reads only the summary section (Statistics,
    channels, chunk indexes), like ``ros2 bag info``.  For a truncated file
    (no footer) it scans what can be recovered, like ``read_log``.
    """
    path = os.fspath(path)
    header: Optional[Header] = None
    try:
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            header = reader.get_header()
            summary = reader.get_summary()
            if summary is not None and summary.statistics is not None:
                stats = summary.statistics
                distro = None
                for meta in reader.iter_metadata():
                    text = meta.metadata.get("serialized_metadata")
                    if meta.name == ROSBAG2_METADATA_NAME and text:
                        distro = (yaml.safe_load(text) or {}).get("ros_distro", distro)
                topics = {}
                for cid, ch in summary.channels.items():
                    schema = summary.schemas.get(ch.schema_id)
                    topics[ch.topic] = TopicSummary(
                        schema.name if schema else "",
                        stats.channel_message_counts.get(cid, 0),
                        dict(ch.metadata))
                has_messages = stats.message_count > 0
                return LogSummary(
                    path=path, complete=True, profile=header.profile, library=header.library,
                    message_count=stats.message_count,
                    start_ns=stats.message_start_time if has_messages else None,
                    end_ns=stats.message_end_time if has_messages else None,
                    chunk_count=stats.chunk_count, topics=topics, ros_distro=distro)
    except Exception:
        pass  # no readable footer/summary: fall through to a scan
    return _summary_by_scan(path)


def _summary_by_scan(path: str) -> LogSummary:
    result = _ScanResult()
    header = None
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    counts: dict[int, int] = {}
    start = end = None
    distro = None
    for record in _scan_records(path, result):
        if isinstance(record, Header):
            header = record
        elif isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Message):
            counts[record.channel_id] = counts.get(record.channel_id, 0) + 1
            start = record.log_time if start is None else min(start, record.log_time)
            end = record.log_time if end is None else max(end, record.log_time)
        elif isinstance(record, Metadata) and record.name == ROSBAG2_METADATA_NAME:
            text = record.metadata.get("serialized_metadata")
            if text:
                distro = (yaml.safe_load(text) or {}).get("ros_distro", distro)
        elif isinstance(record, DataEnd):
            break
    topics = {}
    for cid, ch in channels.items():
        schema = schemas.get(ch.schema_id)
        topics[ch.topic] = TopicSummary(schema.name if schema else "", counts.get(cid, 0),
                                        dict(ch.metadata))
    return LogSummary(
        path=path, complete=False,
        profile=header.profile if header else "", library=header.library if header else "",
        message_count=sum(counts.values()), start_ns=start, end_ns=end,
        chunk_count=result.chunks, topics=topics, ros_distro=distro)

