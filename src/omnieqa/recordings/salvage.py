"""Reading what a damaged ROS bag still holds, front to back, up to the damage.

rosbags opens a ROS 1 bag or an MCAP file through the index at its end, so a recording cut short (a robot's
disk full, a copy interrupted) does not open at all. The records before the cut are intact, though: this reader
walks them in file order, as `rosbag reindex` would, including the readable part of an uncompressed chunk that
the cut went through, and stops where the damage starts. It offers the part of AnyReader's interface that
omnieqa.recordings.rosbag uses (connections, messages, deserialize, topics, start_time, duration,
message_count); reading past the last intact record raises a `Damaged` error saying what broke.
A sqlite3 (.db3) bag cut short declares more pages in its header than the file holds, and sqlite then refuses the
whole file; a copy in memory with the header's page count set to the pages present reads its rows up to the first
missing page (the messages table is kept in insertion order, so that is the messages before the cut).
"""

from __future__ import annotations

import sqlite3
import struct
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path
from typing import BinaryIO, Iterator

_ROS1_MAGIC = b"#ROSBAG V2.0\n"
_MCAP_MAGIC = b"\x89MCAP0\r\n"


class Damaged(Exception):
    """The bag's data ends or breaks here; the message says how."""


@dataclass
class SalvagedConnection:
    """A topic's connection found in the file: what the parts of omnieqa read of rosbags' Connection."""

    id: int
    topic: str
    msgtype: str
    msgcount: int = 0


@dataclass
class _TopicInfo:
    msgtype: str
    msgcount: int


class SalvageReader:
    """The intact records of a ROS 1 `.bag`, an `.mcap` file (bare or in a ROS 2 folder) or a ROS 2 folder's
    `.db3`, in file order."""

    def __init__(self, path: Path):
        self.file = _data_file(path)
        self.is2 = self.file.suffix.lower() in (".mcap", ".db3")
        self._db = _readable_copy(self.file) if self.file.suffix.lower() == ".db3" else None
        self._stamps = [2**63 - 1, 0]
        by_id: dict[int, SalvagedConnection] = {}
        definitions: dict[str, tuple[str, str]] = {}
        damage = None
        try:
            for record in self._records():
                if record[0] == "conn":
                    by_id.setdefault(record[1], SalvagedConnection(record[1], record[2], record[3]))
                    definitions[record[3]] = record[4:]
                elif record[1] in by_id:
                    by_id[record[1]].msgcount += 1
                    self._stamps = [min(self._stamps[0], record[2]), max(self._stamps[1], record[2])]
        except (Damaged, struct.error, KeyError, UnicodeDecodeError) as exc:  # garbage where a record should be
            damage = str(exc)
        if not by_id:
            raise Damaged(damage or "holds no connection records")
        self.connections = list(by_id.values())
        self.store = _typestore(definitions, self.is2)

    # -- the part of AnyReader's interface that is used -------------------------------------------------------
    def __enter__(self):
        return self

    def __exit__(self, *exc_info):
        return False

    @property
    def message_count(self) -> int:
        return sum(c.msgcount for c in self.connections)

    @property
    def start_time(self) -> int:
        return self._stamps[0]

    @property
    def duration(self) -> int:
        return self._stamps[1] - self._stamps[0] + 1 if self.message_count else 0

    @property
    def topics(self) -> dict[str, _TopicInfo]:
        return {c.topic: _TopicInfo(c.msgtype, sum(d.msgcount for d in self.connections if d.topic == c.topic))
                for c in self.connections}

    def messages(self, connections=()) -> Iterator[tuple[SalvagedConnection, int, bytes]]:
        """(connection, log time ns, raw message) of the chosen connections in file order; Damaged at the end
        when the file breaks there."""
        wanted = {c.id: c for c in connections or self.connections}
        for record in self._records():
            if record[0] == "msg" and record[1] in wanted:
                yield wanted[record[1]], record[2], record[3]

    def deserialize(self, data: bytes, msgtype: str):
        if self.is2:
            return self.store.deserialize_cdr(data, msgtype)
        return self.store.deserialize_ros1(data, msgtype)

    # -- records -----------------------------------------------------------------------------------------------
    def _records(self) -> Iterator[tuple]:
        """("conn", id, topic, msgtype, definition format "msg"|"idl"|"", definition) and
        ("msg", connection id, log time ns, data) in file order."""
        if self._db is not None:
            yield from _sqlite_records(self._db)
            return
        with self.file.open("rb") as src:
            if self.is2:
                yield from _mcap_records(src)
            else:
                yield from _ros1_records(src)


def _typestore(definitions: dict[str, tuple[str, str]], is2: bool):
    """A typestore of the message definitions the bag carries (as AnyReader builds one), or of the standard
    types where it carries none (ROS 2 before Iron)."""
    from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

    types: dict = {}
    for msgtype, (encoding, text) in definitions.items():
        if encoding == "msg" and text:
            types.update(get_types_from_msg(text, msgtype))
        elif encoding == "idl" and text:
            types.update(get_types_from_idl(text.split("\n", 1)[1] if text.startswith("=") else text))
    if not types:
        return get_typestore(Stores.ROS2_HUMBLE if is2 else Stores.ROS1_NOETIC)
    store = get_typestore(Stores.EMPTY)
    store.register(types)
    return store


def _data_file(path: Path) -> Path:
    if path.is_dir():
        files = sorted([*path.glob("*.mcap"), *path.glob("*.db3")])
        if len(files) != 1:
            raise Damaged("its storage is not a single .mcap or .db3 file")
        return files[0]
    return path


def _read(src: BinaryIO, size: int, what: str) -> bytes:
    data = src.read(size)
    if len(data) < size:
        raise Damaged(f"the file ends inside {what}")
    return data


# -- ROS 2 sqlite3: the topics and messages tables ---------------------------------------------------------------

def _readable_copy(db: Path) -> sqlite3.Connection:
    """The database in memory, its whole pages only and its header's page count (bytes 28-31) set to them, so that
    sqlite reads what is there instead of refusing a file shorter than its header says. Holds the file in RAM."""
    data = bytearray(db.read_bytes())
    if len(data) < 100 or not data.startswith(b"SQLite format 3\0"):
        raise Damaged("it does not start like an sqlite3 database")
    page = struct.unpack(">H", data[16:18])[0]
    page = 65536 if page == 1 else page
    pages = len(data) // page
    del data[pages * page:]
    data[28:32] = struct.pack(">I", pages)
    con = sqlite3.connect(":memory:")
    con.deserialize(bytes(data))
    return con


def _sqlite_records(con: sqlite3.Connection) -> Iterator[tuple]:
    try:
        for key, topic, msgtype in con.execute("SELECT id, name, type FROM topics ORDER BY id").fetchall():
            yield ("conn", key, topic, msgtype, "", "")
        for key, stamp, data in con.execute("SELECT topic_id, timestamp, data FROM messages ORDER BY id"):
            yield ("msg", key, stamp, bytes(data))
    except sqlite3.DatabaseError as exc:
        raise Damaged(f"its sqlite database breaks here ({exc})") from None


# -- ROS 1: records of (header length, header fields, data length, data) ----------------------------------------

def _ros1_records(src: BinaryIO) -> Iterator[tuple]:
    if src.read(len(_ROS1_MAGIC)) != _ROS1_MAGIC:
        raise Damaged("it does not start like a ROS 1 bag (#ROSBAG V2.0)")
    yield from _ros1_stream(src, in_chunk=False)


def _ros1_stream(src: BinaryIO, in_chunk: bool) -> Iterator[tuple]:
    from rosbags.rosbag1.reader import decompressors
    from rosbags.typesys.msg import normalize_msgtype

    while True:
        size = src.read(4)
        if not size:
            return  # a clean end: the last record was whole
        fields = _ros1_fields(_read(src, _uint32(size), "a record header"))
        data_size = _uint32(_read(src, 4, "a record"))
        op = fields.get("op", b"\xff")[0]
        if op == 0x05:  # a chunk of records, perhaps compressed
            compression = fields.get("compression", b"none").decode()
            data = src.read(data_size)
            if len(data) < data_size and compression != "none":
                raise Damaged(f"the file ends inside a {compression} chunk")
            if compression not in decompressors:
                raise Damaged(f"a chunk has unknown compression {compression!r}")
            yield from _ros1_stream(BytesIO(decompressors[compression](data)), in_chunk=True)
            if len(data) < data_size:
                raise Damaged("the file ends inside a chunk")
            continue
        data = _read(src, data_size, "a record")
        if op == 0x07:
            info = _ros1_fields(data)
            yield ("conn", _uint32(fields["conn"]), fields["topic"].decode(),
                   normalize_msgtype(info["type"].decode()), "msg", info.get("message_definition", b"").decode())
        elif op == 0x02:
            secs, nsecs = struct.unpack("<II", fields["time"])
            yield ("msg", _uint32(fields["conn"]), secs * 1_000_000_000 + nsecs, data)


def _ros1_fields(binary: bytes) -> dict[str, bytes]:
    """A ROS 1 record header: (uint32 length, name=value) fields."""
    fields, pos = {}, 0
    while pos < len(binary):
        (size,) = struct.unpack_from("<I", binary, pos)
        name, sep, value = binary[pos + 4:pos + 4 + size].partition(b"=")
        if not sep or pos + 4 + size > len(binary):
            raise Damaged("a record header is damaged")
        fields[name.decode(errors="replace")] = value
        pos += 4 + size
    return fields


def _uint32(data: bytes) -> int:
    return struct.unpack("<I", data)[0]


# -- MCAP: records of (opcode u8, length u64, content) ----------------------------------------------------------

def _mcap_records(src: BinaryIO) -> Iterator[tuple]:
    if src.read(8) != _MCAP_MAGIC:
        raise Damaged("it does not start like an MCAP file")
    yield from _mcap_stream(src, {})


def _mcap_stream(src: BinaryIO, schemas: dict[int, tuple[str, str, str]]) -> Iterator[tuple]:
    from rosbags.rosbag2.storage_mcap import decompress

    while True:
        op = src.read(1)
        if not op:
            return
        length = struct.unpack("<Q", _read(src, 8, "a record"))[0]
        if op[0] == 0x06:  # a chunk: times, sizes, crc, compression, then its records
            start_end_size_crc = _read(src, 28, "a chunk")
            uncompressed, crc = struct.unpack_from("<QI", start_end_size_crc, 16)
            compression = _read(src, _uint32(_read(src, 4, "a chunk")), "a chunk").decode()
            size = struct.unpack("<Q", _read(src, 8, "a chunk"))[0]
            data = src.read(size)
            if compression == "":
                yield from _mcap_stream(BytesIO(data), schemas)
            elif len(data) == size:
                yield from _mcap_stream(BytesIO(decompress(data, compression, uncompressed, crc)), schemas)
            if len(data) < size:
                raise Damaged("the file ends inside a chunk")
            continue
        body = BytesIO(_read(src, length, "a record"))
        if op[0] == 0x03:  # schema: id, name, encoding, data
            (key,) = struct.unpack("<H", body.read(2))
            name, encoding, text = _mcap_string(body), _mcap_string(body), _mcap_string(body)
            schemas[key] = (name, {"ros2msg": "msg", "ros2idl": "idl"}.get(encoding, ""), text)
        elif op[0] == 0x04:  # channel: id, schema id, topic, ...
            key, schema = struct.unpack("<HH", body.read(4))
            yield ("conn", key, _mcap_string(body), *schemas.get(schema, ("", "", "")))
        elif op[0] == 0x05:  # message: channel id, sequence, log time, publish time, data
            key, _, log_time, _ = struct.unpack("<HIQQ", body.read(22))
            yield ("msg", key, log_time, body.read())
        elif op[0] in (0x02, 0x0F):  # footer or data end: what follows is the index
            return


def _mcap_string(body: BytesIO) -> str:
    (size,) = struct.unpack("<I", body.read(4))
    return body.read(size).decode()
