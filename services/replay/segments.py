"""Append-only replay persistence: episodes as wire records in numbered segment files.

A record is ``length (uint32 LE) | crc32 (uint32 LE) | payload``, the payload an encoded
``EpisodeMessage``. Writes append to the newest segment and roll over to a new file past
``segment_bytes``; old segments are deleted once every episode in them has been evicted
from a store of ``capacity`` episodes. Reading stops cleanly at a torn tail (a crash in
the middle of a write) and skips records whose checksum or decoding fails, counting
both, so a restart restores everything that was fully written.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from common.wire import DEFAULT_MAX_BYTES, EpisodeMessage, WireError, decode, encode

HEADER = struct.Struct("<II")
PREFIX = "segment-"
SUFFIX = ".gspl"


@dataclass
class ReadStats:
    """What a restore found."""

    records: int = 0
    corrupt: int = 0
    torn_tail: bool = False


def _segment_files(folder: Path) -> list[Path]:
    return sorted(folder.glob(f"{PREFIX}*{SUFFIX}"))


def _segment_number(path: Path) -> int:
    return int(path.name[len(PREFIX) : -len(SUFFIX)])


class SegmentWriter:
    """Appends episodes durably; one open file at a time."""

    def __init__(self, folder: Path, segment_bytes: int = 64 * 1024 * 1024) -> None:
        self.folder = folder
        self.folder.mkdir(parents=True, exist_ok=True)
        self.segment_bytes = segment_bytes
        existing = _segment_files(folder)
        self._number = _segment_number(existing[-1]) + 1 if existing else 1
        self._file = self._open_new()
        self._counts = {_segment_number(p): _count_records(p) for p in existing}

    def _open_new(self):
        path = self.folder / f"{PREFIX}{self._number:06d}{SUFFIX}"
        return path.open("ab")

    def append(self, message: EpisodeMessage, flush: bool = True) -> int:
        """Write one episode; returns the record size in bytes."""
        return self.append_encoded(encode(message), flush)

    def append_encoded(self, payload: bytes, flush: bool = True) -> int:
        """Write one episode already encoded with ``common.wire.encode``."""
        record = HEADER.pack(len(payload), zlib.crc32(payload)) + payload
        self._file.write(record)
        if flush:
            self._file.flush()
        self._counts[self._number] = self._counts.get(self._number, 0) + 1
        if self._file.tell() >= self.segment_bytes:
            self._file.close()
            self._number += 1
            self._file = self._open_new()
        return len(record)

    def prune(self, keep_episodes: int) -> list[Path]:
        """Delete the oldest closed segments holding only episodes beyond the newest
        ``keep_episodes``; returns the deleted paths."""
        deleted: list[Path] = []
        newer = 0
        for number in sorted(self._counts, reverse=True):
            count = self._counts[number]
            if number != self._number and newer >= keep_episodes:
                path = self.folder / f"{PREFIX}{number:06d}{SUFFIX}"
                path.unlink(missing_ok=True)
                del self._counts[number]
                deleted.append(path)
                continue
            newer += count
        return deleted

    def sync(self) -> None:
        """Flush the open segment to disk."""
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        """Flush and close the open segment."""
        self._file.close()


def _count_records(path: Path) -> int:
    """Number of whole records in a segment, from the headers alone."""
    count, size = 0, path.stat().st_size
    with path.open("rb") as fh:
        while (header := fh.read(HEADER.size)) and len(header) == HEADER.size:
            length, _ = HEADER.unpack(header)
            if fh.tell() + length > size:
                break
            fh.seek(length, 1)
            count += 1
    return count


def read_segments(
    folder: Path, max_bytes: int = DEFAULT_MAX_BYTES, stats: ReadStats | None = None
) -> Iterator[EpisodeMessage]:
    """Yield every intact episode, oldest first."""
    stats = stats if stats is not None else ReadStats()
    if not folder.exists():
        return
    for path in _segment_files(folder):
        with path.open("rb") as fh:
            while True:
                header = fh.read(HEADER.size)
                if not header:
                    break
                if len(header) < HEADER.size:
                    stats.torn_tail = True
                    break
                length, crc = HEADER.unpack(header)
                if length > max_bytes:
                    stats.corrupt += 1
                    break
                payload = fh.read(length)
                if len(payload) < length:
                    stats.torn_tail = True
                    break
                if zlib.crc32(payload) != crc:
                    stats.corrupt += 1
                    continue
                try:
                    message = decode(payload, max_bytes=max_bytes, expect=EpisodeMessage)
                except WireError:
                    stats.corrupt += 1
                    continue
                stats.records += 1
                yield message
