"""Episode files: append-only, crash-safe, readable with nothing but msgpack.

An episode is a folder::

    ep-000007/
      meta.json        # written at start (status "incomplete"), replaced atomically at the end
      frames.rec       # TactileFrame records, as received (encoded image bytes kept)
      state.rec        # RobotState records (1 kHz)
      truth.rec        # sim only: ground truth of each rendered camera frame

Every ``.rec`` file is a sequence of records, each ``uint32 length | uint32 crc32 |
payload`` (little endian), the payload a msgpack map ``{"recv_wall_ns": int,
"msg": bytes}`` where ``msg`` is the message exactly as it crossed the wire
(itself a msgpack map, see DESIGN.md "Messages"), or for ``truth.rec`` a plain
msgpack map of ground-truth fields. A record is handed to the OS in one
``write`` and flushed, so a process killed at any point leaves every earlier
record intact; a torn last record fails its length or CRC and the reader stops
there and says so. The full layout is in docs/dataset-format.md.
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import msgpack

FORMAT_NAME = "tfm-episode"
FORMAT_VERSION = 1
STREAMS = ("frames", "state", "truth")
_HEADER = struct.Struct("<II")
#: A record larger than this is treated as corruption (a 1280x720 bgr8 frame is 2.7 MiB).
MAX_RECORD_BYTES = 64 * 1024 * 1024


class EpisodeError(ValueError):
    """An episode folder or record file is missing, malformed or of another version."""


def _write_json_atomic(path: Path, obj: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", encoding="utf-8") as fh:
        json.dump(obj, fh, indent=1, sort_keys=True)
        fh.write("\n")
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


class RecordWriter:
    """Appends length-prefixed, checksummed msgpack records to one stream file."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.count = 0
        # Unbuffered: each record reaches the OS in a single write, so a SIGKILL
        # can lose at most the record being written, never an earlier one.
        self._fh: BinaryIO = path.open("ab", buffering=0)

    def append(self, record: dict[str, Any]) -> None:
        payload = msgpack.packb(record, use_bin_type=True)
        self._fh.write(_HEADER.pack(len(payload), zlib.crc32(payload)) + payload)
        self.count += 1

    def close(self, sync: bool = True) -> None:
        if self._fh.closed:
            return
        if sync:
            os.fsync(self._fh.fileno())
        self._fh.close()


@dataclass
class ReadResult:
    """Records of one stream and whether its tail was torn."""

    records: list[dict[str, Any]] = field(default_factory=list)
    truncated: bool = False  # the file ended inside a record, or the last record failed its CRC
    detail: str = ""


def iter_records(path: Path) -> Iterator[dict[str, Any]]:
    """Records of a ``.rec`` file; stops silently at a torn tail (see :func:`read_records`)."""
    yield from read_records(path).records


def read_records(path: Path) -> ReadResult:
    """Every intact record of a ``.rec`` file, in order."""
    out = ReadResult()
    if not path.exists():
        return out
    data = path.read_bytes()
    pos = 0
    while pos < len(data):
        if pos + _HEADER.size > len(data):
            out.truncated, out.detail = True, f"header cut at byte {pos}"
            break
        length, crc = _HEADER.unpack_from(data, pos)
        start = pos + _HEADER.size
        if length > MAX_RECORD_BYTES or start + length > len(data):
            out.truncated, out.detail = True, f"record at byte {pos} cut or oversized ({length} B)"
            break
        payload = data[start:start + length]
        if zlib.crc32(payload) != crc:
            out.truncated, out.detail = True, f"CRC mismatch at byte {pos}"
            break
        try:
            record = msgpack.unpackb(payload, raw=False, strict_map_key=True)
        except Exception as exc:  # msgpack raises several types; all mean corruption
            raise EpisodeError(f"{path}: record at byte {pos} passed its CRC but is not msgpack: {exc}") \
                from None
        if not isinstance(record, dict):
            raise EpisodeError(f"{path}: record at byte {pos} is not a map")
        out.records.append(record)
        pos = start + length
    return out


class EpisodeWriter:
    """Writes one episode folder; use as a context manager.

    ``meta`` is stored at start with ``status: "incomplete"``; :meth:`finish`
    (or leaving the ``with`` block normally) rewrites it with ``"complete"``,
    the record counts and any ``summary`` fields. An exception inside the block
    finalises it as ``"failed"``; a killed process leaves ``"incomplete"``.
    """

    def __init__(self, folder: Path, meta: dict[str, Any]) -> None:
        if folder.exists() and any(folder.iterdir()):
            raise EpisodeError(f"{folder}: episode folder exists and is not empty (append-only)")
        folder.mkdir(parents=True, exist_ok=True)
        self.folder = folder
        self.meta: dict[str, Any] = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION,
                                     **meta, "status": "incomplete"}
        _write_json_atomic(folder / "meta.json", self.meta)
        self._writers = {name: RecordWriter(folder / f"{name}.rec") for name in STREAMS}
        self._done = False

    def frame(self, wire_bytes: bytes, recv_wall_ns: int) -> None:
        """A TactileFrame exactly as received (its encoded wire bytes)."""
        self._writers["frames"].append({"recv_wall_ns": int(recv_wall_ns), "msg": bytes(wire_bytes)})

    def state(self, wire_bytes: bytes, recv_wall_ns: int) -> None:
        """A RobotState exactly as received."""
        self._writers["state"].append({"recv_wall_ns": int(recv_wall_ns), "msg": bytes(wire_bytes)})

    def truth(self, fields: dict[str, Any]) -> None:
        """Ground truth of one rendered frame (sim): plain msgpack map."""
        self._writers["truth"].append(fields)

    @property
    def counts(self) -> dict[str, int]:
        return {name: w.count for name, w in self._writers.items()}

    def finish(self, status: str = "complete", **summary: Any) -> None:
        if self._done:
            return
        self._done = True
        for w in self._writers.values():
            w.close()
        self.meta.update(summary)
        self.meta["status"] = status
        self.meta["counts"] = self.counts
        _write_json_atomic(self.folder / "meta.json", self.meta)

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        self.finish("complete" if exc_type is None else "failed",
                    **({} if exc_type is None else {"error": exc_type.__name__}))


@dataclass
class Episode:
    """One episode read back: metadata, records and what was cut by a crash."""

    folder: Path
    meta: dict[str, Any]
    frames: list[dict[str, Any]]  # {"recv_wall_ns", "msg"}
    state: list[dict[str, Any]]
    truth: list[dict[str, Any]]
    truncated: dict[str, bool]

    @property
    def complete(self) -> bool:
        return self.meta.get("status") == "complete"


def read_meta(folder: Path) -> dict[str, Any]:
    path = folder / "meta.json"
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise EpisodeError(f"{folder}: no meta.json (not an episode folder)") from None
    except json.JSONDecodeError as exc:
        raise EpisodeError(f"{path}: not valid JSON: {exc}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        raise EpisodeError(f"{path}: not a {FORMAT_NAME} file")
    if meta.get("format_version") != FORMAT_VERSION:
        raise EpisodeError(f"{path}: format_version {meta.get('format_version')!r}, "
                           f"this build reads {FORMAT_VERSION}")
    return meta


def read_episode(folder: Path) -> Episode:
    meta = read_meta(folder)
    results = {name: read_records(folder / f"{name}.rec") for name in STREAMS}
    return Episode(folder=folder, meta=meta, frames=results["frames"].records,
                   state=results["state"].records, truth=results["truth"].records,
                   truncated={name: r.truncated for name, r in results.items()})


def list_episodes(root: Path) -> list[Path]:
    """Episode folders under a dataset folder, in name order."""
    if not root.is_dir():
        raise EpisodeError(f"{root}: not a folder")
    return sorted(p for p in root.iterdir() if p.is_dir() and (p / "meta.json").exists())
