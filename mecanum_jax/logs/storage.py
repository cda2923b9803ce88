"""Storage: the files of a recording (one file, a rosbag2 folder, split parts) and one pass
over them that gathers channels, raw messages and metadata (:class:`Raw`), before decoding.

MCAP is read through its index, and record by record where reading through the index fails (salvaging
what precedes the damage); rosbag2 sqlite3 and ROS 1 bags through the ``rosbags`` package
and its type store."""

from __future__ import annotations

import dataclasses
import io
import re
from pathlib import Path
from typing import Any

from .types import DamagedLogError, LogError, NotMcapError

_MAGIC = b"\x89MCAP0\r\n"
_SQLITE_MAGIC = b"SQLite format 3\x00"
_ROS1_MAGIC = b"#ROSBAG V"


def _is_mcap(path: Path) -> bool:
    with open(path, "rb") as fh:
        return fh.read(len(_MAGIC)) == _MAGIC


def _split_order(p: Path):
    m = re.search(r"_(\d+)\.[a-z0-9]+$", p.name)
    return (int(m.group(1)) if m else -1, p.name)


def _split_parts(folder: Path, files: list[Path], ext: str) -> list[Path]:
    """``files`` if they can be the parts of one split recording (one file, or names
    ``STEM_0``, ``STEM_1``, ... of one stem); a folder of unrelated recordings is refused
    rather than merged into one run."""
    if len(files) > 1:
        stems = {re.sub(r"_\d+$", "", f.stem) for f in files}
        if len(stems) > 1 or not all(re.search(r"_\d+$", f.stem) for f in files):
            raise NotMcapError(
                f"{folder}: {len(files)} {ext} files and no metadata.yaml that lists them, and they are not the "
                f"parts of one split recording (NAME_0{ext}, NAME_1{ext}, ...): give one file"
            )
    return files


def _log_files(path: Path) -> tuple[str, list[Path]]:
    """The storage of a recording (``mcap``, ``sqlite3``, ``rosbag2`` for a folder of .db3
    files with metadata.yaml, ``rosbag1``) and its files in order."""
    if path.is_dir():
        meta = path / "metadata.yaml"
        text = meta.read_text(errors="replace") if meta.is_file() else ""
        names = re.findall(r"^\s*-\s*(\S+\.mcap)\s*$", text, re.M)
        listed = [path / n for n in names if (path / n).is_file()]
        if not listed:
            listed = _split_parts(path, sorted(path.glob("*.mcap"), key=_split_order), ".mcap")
        if listed:
            return "mcap", listed
        names = re.findall(r"^\s*-\s*(\S+\.db3(?:\.zstd)?)\s*$", text, re.M)
        listed = [path / Path(n).name for n in names if (path / Path(n).name).is_file()]
        if not listed:
            listed = _split_parts(path, sorted(path.glob("*.db3"), key=_split_order), ".db3")
        if listed:
            return ("rosbag2" if text else "sqlite3"), listed
        listed = _split_parts(path, sorted(path.glob("*.bag"), key=_split_order), ".bag")
        if listed:
            return "rosbag1", listed
        raise NotMcapError(
            f"{path}: folder holds no recording (.mcap, .db3 or .bag files; a rosbag2 folder has "
            "metadata.yaml and *_0.mcap or *_0.db3)"
        )
    if not path.exists():
        raise LogError(f"{path}: no such file or folder")
    with open(path, "rb") as fh:
        head = fh.read(16)
    if head.startswith(_SQLITE_MAGIC):
        if path.suffix != ".db3":
            raise NotMcapError(f"{path}: an SQLite file; a rosbag2 sqlite3 recording is named *.db3")
        return "sqlite3", [path]
    if head.startswith(_ROS1_MAGIC):
        if not head.startswith(_ROS1_MAGIC + b"2.0"):
            version = head[len(_ROS1_MAGIC) :].split(b"\n")[0].decode(errors="replace")
            raise NotMcapError(f"{path}: a ROS 1 bag of format {version}; only format 2.0 can be read")
        return "rosbag1", [path]
    return "mcap", [path]  # _gather says so where it is not MCAP either


@dataclasses.dataclass
class Raw:
    """What one pass over the files gathered, before decoding."""

    channels: dict[str, tuple[str, str]] = dataclasses.field(default_factory=dict)  # topic -> (type, encoding)
    messages: dict[str, list[tuple[int, bytes, Any]]] = dataclasses.field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = dataclasses.field(default_factory=dict)
    notes: list[str] = dataclasses.field(default_factory=list)
    #: rosbags' type store for sqlite3 and ROS 1 storage (the third item of a message is
    #: then its connection); None for MCAP (a schema, decoded by mcap_ros2).
    typestore: Any = None
    ros1: bool = False


def _scan_indexed(fh, wanted: set[str], raw: Raw) -> None:
    from mcap.reader import make_reader

    # CRCs catch a chunk that decompresses to garbage; the linear scan then skips it.
    reader = make_reader(fh, validate_crcs=True)
    summary = reader.get_summary()
    if summary is not None:
        for ch in summary.channels.values():
            sc = summary.schemas.get(ch.schema_id)
            raw.channels[ch.topic] = (sc.name if sc else "", ch.message_encoding)
    if isinstance(wanted, AllTopics):
        topics = None
    else:
        topics = [t for t in wanted if t in raw.channels] if summary is not None else list(wanted)
    found: dict[str, list] = {}
    if topics is None or topics:
        for schema, channel, message in reader.iter_messages(topics=topics, log_time_order=False):
            raw.channels.setdefault(channel.topic, (schema.name if schema else "", channel.message_encoding))
            found.setdefault(channel.topic, []).append((message.log_time, message.data, schema))
    metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    for topic, items in found.items():
        raw.messages.setdefault(topic, []).extend(items)
    raw.metadata.update(metadata)


def _scan_linear(fh, wanted: set[str], raw: Raw, name: str) -> None:
    """Record by record; skips chunks that fail to decompress, stops at the damage."""
    from mcap.records import Channel, Chunk, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader, breakup_chunk

    size = fh.seek(0, io.SEEK_END)
    fh.seek(0)
    schemas: dict[int, Any] = {}
    chan: dict[int, Any] = {}
    kept = skipped_chunks = 0

    def take(record) -> None:
        nonlocal kept
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            chan[record.id] = record
            sc = schemas.get(record.schema_id)
            raw.channels.setdefault(record.topic, (sc.name if sc else "", record.message_encoding))
        elif isinstance(record, Message):
            ch = chan.get(record.channel_id)
            if ch is not None and ch.topic in wanted:
                raw.messages.setdefault(ch.topic, []).append((record.log_time, record.data, schemas.get(ch.schema_id)))
                kept += 1
        elif isinstance(record, Metadata):
            raw.metadata[record.name] = dict(record.metadata)

    reader = StreamReader(fh, emit_chunks=True, record_size_limit=size)
    try:
        for record in reader.records:
            if isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except Exception:  # noqa: BLE001 -- any decompression or CRC failure
                    skipped_chunks += 1
                    continue
                for r in inner:
                    take(r)
            else:
                take(record)
    except Exception as exc:  # noqa: BLE001 -- truncation surfaces as many error types
        raw.notes.append(
            f"{name}: damaged at byte {fh.tell()} of {size} ({type(exc).__name__}); kept the {kept} messages before it"
        )
    if skipped_chunks:
        raw.notes.append(f"{name}: skipped {skipped_chunks} chunk(s) that would not decompress")


def _gather(files: list[Path], wanted: set[str]) -> Raw:
    raw = Raw()
    for path in files:
        if not _is_mcap(path):
            raise NotMcapError(
                f"{path}: not an MCAP file, rosbag2 .db3 or ROS 1 bag (it starts with none of their magic bytes)"
            )
        with open(path, "rb") as fh:
            attempt = Raw()
            try:
                _scan_indexed(fh, wanted, attempt)
            except Exception as exc:  # noqa: BLE001 -- fall back to the linear scan
                attempt = Raw()
                attempt.notes.append(f"{path}: indexed read failed ({type(exc).__name__}); read it linearly")
                fh.seek(0)
                _scan_linear(fh, wanted, attempt, str(path))
        for topic, value in attempt.channels.items():
            raw.channels.setdefault(topic, value)
        for topic, items in attempt.messages.items():
            raw.messages.setdefault(topic, []).extend(items)
        raw.metadata.update(attempt.metadata)
        raw.notes.extend(attempt.notes)
    return raw


def _register_types(raw: Raw, connections) -> None:
    """Make the types of ``connections`` decodable: rosbags' store of the distribution
    (ROS 2 Humble, ROS 1 Noetic: the common messages) plus the definitions the recording
    carries for the others."""
    from rosbags.interfaces import MessageDefinitionFormat
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    if raw.typestore is None:
        raw.typestore = get_typestore(Stores.ROS1_NOETIC if raw.ros1 else Stores.ROS2_HUMBLE)
    store = raw.typestore
    for conn in connections:
        if conn.msgtype in store.fielddefs or conn.msgdef.format != MessageDefinitionFormat.MSG:
            continue
        try:
            types = get_types_from_msg(conn.msgdef.data, conn.msgtype)
            store.register({k: v for k, v in types.items() if k not in store.fielddefs})
        except Exception:  # noqa: BLE001, S112 -- a definition rosbags cannot parse: not decodable
            continue


def _gather_rosbags(kind: str, path: Path, files: list[Path], wanted: set[str]) -> Raw:
    """What :func:`_gather` does for MCAP, for sqlite3 and ROS 1 storage (through rosbags):
    channels, the raw messages of the wanted topics, and what went wrong."""
    from rosbags.rosbag1 import Reader as Reader1
    from rosbags.rosbag2 import Reader as Reader2

    what = "ROS 1 bag" if kind == "rosbag1" else "rosbag2 sqlite3 recording"

    def take(reader, raw: Raw, name: str) -> None:
        for conn in reader.connections:
            encoding = "ros1" if raw.ros1 else conn.ext.serialization_format
            raw.channels.setdefault(conn.topic, (conn.msgtype, encoding))
        conns = [c for c in reader.connections if c.topic in wanted]
        if not conns:  # an empty list would read every message
            return
        _register_types(raw, conns)
        kept = 0
        try:
            for conn, timestamp, data in reader.messages(connections=conns):
                raw.messages.setdefault(conn.topic, []).append((int(timestamp), bytes(data), conn))
                kept += 1
        except Exception as exc:  # noqa: BLE001 -- a damaged file: keep what came before
            raw.notes.append(f"{name}: damaged ({type(exc).__name__}: {exc}); kept the {kept} messages before it")

    def open_reader(target: Path):
        reader = (Reader1 if kind == "rosbag1" else Reader2)(target)
        reader.open()
        return reader

    def read(target: Path, raw: Raw) -> None:
        try:
            reader = open_reader(target)
        except Exception as exc:  # noqa: BLE001 -- rosbags raises many kinds
            fix = "; `rosbag reindex` repairs a bag cut short" if kind == "rosbag1" else ""
            raise DamagedLogError(
                f"{target}: cannot be read as a {what} ({type(exc).__name__}: {str(exc).rstrip('.')}){fix}"
            ) from None
        try:
            take(reader, raw, str(target))
        finally:
            reader.close()

    raw = Raw(ros1=kind == "rosbag1")
    if kind == "rosbag2":  # a folder with metadata.yaml: rosbags reads the split files in order
        try:
            read_whole = open_reader(path)
        except Exception as exc:  # noqa: BLE001 -- then each .db3 file on its own
            raw.notes.append(
                f"{path / 'metadata.yaml'}: not usable ({type(exc).__name__}: "
                f"{str(exc).rstrip('.')}); read the .db3 files on their own"
            )
        else:
            try:
                take(read_whole, raw, str(path))
            finally:
                read_whole.close()
            return raw
    for target in files:
        read(target, raw)
    return raw


def read_recording(path: Path, wanted) -> tuple[list[Path], Raw]:
    kind, files = _log_files(path)
    if kind == "mcap":
        return files, _gather(files, wanted)
    return files, _gather_rosbags(kind, path, files, wanted)


class AllTopics(set):
    def __contains__(self, item) -> bool:  # every topic is wanted
        return True
