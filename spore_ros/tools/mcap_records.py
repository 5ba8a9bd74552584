"""A bounded reader of MCAP records (schema, channel, message, metadata) in file order, for bags that may be damaged
or hostile: every length is checked against the limits below before anything is read or allocated, chunks are
decompressed piecewise up to the size they declare (a chunk inflating to more is corrupt), and chunk and
data-section CRCs are checked. What it finds wrong raises :class:`McapDamage` (:class:`McapOverLimit` for a record
or chunk beyond the limits); the caller (:mod:`spore_ros.tools.bag_io`) names the file.
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from msg_bridge.images import MAX_PIXELS

#: the 8 bytes an MCAP file starts and ends with
MCAP_MAGIC = b"\x89MCAP0\r\n"
#: Largest message record read (bytes): the largest image :mod:`msg_bridge` accepts (``MAX_PIXELS`` = 4096 x 4096
#: as 32FC1 is 64 MiB; a 1920 x 1200 32FC1 depth image is 9.2 MB) plus 1 MiB for its header and other fields.
MAX_RECORD_BYTES = 4 * MAX_PIXELS + (1 << 20)
#: Largest schema, channel or metadata record (bytes): a ``ros2msg`` schema with its dependencies is ~5 KB
#: (sensor_msgs/Image), a ``spore.frame`` metadata record ~200 B; 1 MiB leaves room for recorded bags' own.
MAX_SMALL_RECORD_BYTES = 1 << 20
#: Largest chunk, compressed or uncompressed (bytes). Writers cut chunks at 0.5-4 MiB (ours 512 KiB) but a chunk
#: holds at least one whole message, so twice :data:`MAX_RECORD_BYTES`. The declared uncompressed size is
#: checked before anything is decompressed, and decompression stops at it (a chunk inflating to more is corrupt).
MAX_CHUNK_BYTES = 2 * MAX_RECORD_BYTES
_PIECE = 1 << 20  # bytes read or decompressed at a time
_OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, _OP_CHUNK = 0x02, 0x03, 0x04, 0x05, 0x06
OP_METADATA, _OP_DATA_END = 0x0C, 0x0F
_RECORD_NAMES = {OP_SCHEMA: "schema", OP_CHANNEL: "channel", OP_MESSAGE: "message", OP_METADATA: "metadata"}


class McapDamage(Exception):
    """What the bounded MCAP reader found wrong (truncated, corrupt); the caller names the file."""


class McapOverLimit(McapDamage):
    """A record or chunk larger than the reader's limits (refused before it is read)."""


class _FileSource:
    """Exact reads from the bag file, never past its end, with the running CRC32 of every byte read."""

    def __init__(self, fh: Any) -> None:
        self.fh, self.crc = fh, 0
        self.left = os.fstat(fh.fileno()).st_size - fh.tell()

    def read(self, n: int) -> bytes:
        if n > self.left:
            raise McapDamage("the file ends inside a record")
        data = self.fh.read(n)
        if len(data) != n:
            raise McapDamage("the file ends inside a record")
        self.left -= n
        self.crc = zlib.crc32(data, self.crc)
        return data

    def skip(self, n: int) -> None:
        while n > 0:
            n -= len(self.read(min(n, _PIECE)))


class _Limited:
    """The next ``n`` bytes of a source as a file object (``read`` returns b"" at their end): a chunk's data."""

    def __init__(self, src: Any, n: int) -> None:
        self.src, self.left = src, n

    def read(self, size: int = -1) -> bytes:
        size = self.left if size is None or size < 0 else min(size, self.left)
        self.left -= size
        return self.src.read(size) if size else b""


def _inflate(raw: _Limited, compression: str) -> Iterator[bytes]:
    """The uncompressed bytes of a chunk's data, in pieces of at most :data:`_PIECE` bytes (a bomb is never
    decompressed further than the caller reads)."""
    try:
        if compression == "":
            while piece := raw.read(_PIECE):
                yield piece
        elif compression == "zstd":
            import zstandard

            reader = zstandard.ZstdDecompressor().stream_reader(raw, read_size=_PIECE)
            while piece := reader.read(_PIECE):
                yield piece
        else:  # lz4
            import lz4.frame

            dec = lz4.frame.LZ4FrameDecompressor()
            while not dec.eof:
                data = raw.read(_PIECE) if dec.needs_input else b""
                if dec.needs_input and not data:
                    raise McapDamage("the lz4 data of a chunk ends inside its frame")
                if piece := dec.decompress(data, max_length=_PIECE):
                    yield piece
    except McapDamage:
        raise
    except Exception as err:  # zstandard.ZstdError, lz4's RuntimeError
        raise McapDamage(f"cannot decompress a {compression} chunk: {str(err)[:200]}") from err


class _ChunkSource:
    """Exact reads from the records of one chunk, decompressed piecewise: never more than the ``size`` bytes the
    chunk declares (:meth:`finish` checks that it holds exactly those, and their CRC)."""

    def __init__(self, raw: _Limited, compression: str, size: int) -> None:
        self.raw, self.pieces = raw, _inflate(raw, compression)
        self.cur, self.off, self.left, self.crc = b"", 0, size, 0

    def _next_piece(self) -> bool:
        self.cur, self.off = next(self.pieces, b""), 0
        self.crc = zlib.crc32(self.cur, self.crc)
        return bool(self.cur)

    def read(self, n: int) -> bytes | bytearray:
        """The next ``n`` bytes (a bytearray filled in place when they span pieces: no second copy)."""
        if n > self.left:
            raise McapDamage("a record overruns its chunk")
        self.left -= n
        if self.off + n <= len(self.cur):
            self.off += n
            return self.cur[self.off - n : self.off]
        out, pos = bytearray(n), 0
        while pos < n:
            if self.off == len(self.cur) and not self._next_piece():
                raise McapDamage("a chunk decompresses to fewer bytes than it declares")
            take = min(n - pos, len(self.cur) - self.off)
            out[pos : pos + take] = memoryview(self.cur)[self.off : self.off + take]
            self.off += take
            pos += take
        return out

    def skip(self, n: int) -> None:
        while n > 0:
            n -= len(self.read(min(n, _PIECE)))

    def finish(self, crc: int) -> None:
        if self.off < len(self.cur) or self._next_piece():
            raise McapDamage("a chunk decompresses to more bytes than it declares")
        if crc and self.crc != crc:
            raise McapDamage(f"chunk CRC mismatch (stored {crc:#010x}, computed {self.crc:#010x})")
        while self.raw.read(_PIECE):  # whatever compressed bytes follow the end of the frame
            pass


class McapRecords:
    """The records of an MCAP file in file order, read with the limits of this module: every length is checked before
    anything is allocated, chunks are decompressed piecewise, chunk and data-section CRCs are checked.

    ``parse``: the opcodes to return (schema, channel, message, metadata); other records are skipped, and chunks
    are only decompressed when one of the first three is wanted. ``messages_of``: called with a message record's
    channel id before its data is read; a message of a channel it refuses is skipped. Records are handed over one
    at a time, also from inside a chunk, so memory does not grow with the records of a chunk. Raises
    :class:`McapDamage`."""

    def __init__(self, fh: Any, parse: Iterable[int], messages_of: Callable[[int], bool] | None = None) -> None:
        self.src, self.parse, self.messages_of = _FileSource(fh), frozenset(parse), messages_of

    def __iter__(self) -> Iterator[Any]:
        if self.src.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise McapDamage("bad magic")
        decode_chunks = bool(self.parse & {OP_SCHEMA, OP_CHANNEL, OP_MESSAGE})
        while True:
            crc_before = self.src.crc
            opcode, length = struct.unpack("<BQ", self.src.read(9))
            if length > self.src.left:
                raise McapDamage("the file ends inside a record")
            if opcode == _OP_CHUNK and decode_chunks:
                yield from self._chunk(length)
            elif opcode == _OP_DATA_END and length >= 4:
                (stored,) = struct.unpack("<I", self.src.read(4))
                self.src.skip(length - 4)
                if stored and stored != crc_before:
                    raise McapDamage(f"data section CRC mismatch (stored {stored:#010x}, computed {crc_before:#010x})")
            elif opcode == _OP_FOOTER:
                self.src.skip(length)
                if self.src.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                    raise McapDamage("bad magic at the end")
                return
            elif (rec := self._record(opcode, length, self.src)) is not None:
                yield rec

    def _record(self, opcode: int, length: int, src: Any) -> Any:
        """One record's body from ``src`` (the file or a chunk): parsed when wanted, else skipped."""
        from mcap.data_stream import ReadDataStream
        from mcap.exceptions import EndOfFile
        from mcap.records import Channel, Message, Metadata, Schema

        if opcode == 0:
            raise McapDamage("a record with opcode 0 (zeroed or corrupt data)")
        if opcode not in self.parse:
            src.skip(length)
            return None
        limit = MAX_RECORD_BYTES if opcode == OP_MESSAGE else MAX_SMALL_RECORD_BYTES
        if length > limit:
            raise McapOverLimit(f"a {_RECORD_NAMES[opcode]} record of {length} bytes, more than the limit of {limit}")
        if opcode == OP_MESSAGE:
            if length < 22:
                raise McapDamage(f"a message record of {length} bytes, shorter than its fields")
            channel_id, sequence, log_time, publish_time = struct.unpack("<HIQQ", src.read(22))
            if self.messages_of is not None and not self.messages_of(channel_id):
                src.skip(length - 22)
                return None
            return Message(channel_id, log_time, src.read(length - 22), publish_time, sequence)
        cls = {OP_SCHEMA: Schema, OP_CHANNEL: Channel, OP_METADATA: Metadata}[opcode]
        try:
            return cls.read(ReadDataStream(io.BytesIO(src.read(length))))
        except (EndOfFile, struct.error, UnicodeDecodeError) as err:
            raise McapDamage(
                f"a {_RECORD_NAMES[opcode]} record shorter than its fields ({type(err).__name__})"
            ) from err

    def _chunk(self, length: int) -> Iterator[Any]:
        """The wanted records of one chunk, one at a time (its declared size checked against :data:`MAX_CHUNK_BYTES`
        first)."""
        _start, _end, size, crc, name_len = struct.unpack("<QQQII", self.src.read(32))
        if name_len > 16:
            raise McapDamage(f"a chunk whose compression name is {name_len} bytes long")
        compression = self.src.read(name_len).decode("ascii", "replace")
        (data_len,) = struct.unpack("<Q", self.src.read(8))
        if data_len > length - 40 - name_len:
            raise McapDamage("a chunk whose data overruns its record")
        if compression not in ("", "zstd", "lz4"):
            raise McapDamage(f"a chunk with unsupported compression {compression!r}")
        if size > MAX_CHUNK_BYTES or data_len > MAX_CHUNK_BYTES:
            raise McapOverLimit(
                f"chunk declares {size} bytes uncompressed ({data_len} stored), more than the limit "
                f"of {MAX_CHUNK_BYTES}"
            )
        chunk = _ChunkSource(_Limited(self.src, data_len), compression, size)
        while chunk.left:
            opcode, rec_len = struct.unpack("<BQ", chunk.read(9))
            if (rec := self._record(opcode, rec_len, chunk)) is not None:
                yield rec
        chunk.finish(crc)
        self.src.skip(length - 40 - name_len - data_len)
