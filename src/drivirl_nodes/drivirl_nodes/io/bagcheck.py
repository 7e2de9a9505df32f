"""Bag health: /traffic frame continuity (lost/duplicated frames), one source per bag, and MCAP
chunk CRCs. No rclpy.

The recorder counts frames as it writes them (``FrameContinuity``) and stores the counts as
rosbag2 custom data (``drivirl.traffic.*``, plus the replay's published count when it learned
it). Readers recompute the same counts from the bag's own /traffic messages and merge both
(``TrafficIntegrity``), so a bag written by anything else is checked too.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from mcap.records import Chunk
from mcap.stream_reader import StreamReader

from drivirl_nodes.core.errors import DataError

KEY = "drivirl.traffic."
PUBLISHED_KEY = "drivirl.replay.published_frames"
FRAME_DT_S = 0.1
TIME_BASE_TOL_S = 1e-3      # snapshots of one source share t_s - frame * 0.1 to the ms


class FrameContinuity:
    """Running count of /traffic frame numbers as they are written: a frame more than one after
    the previous one opens a gap; a frame not after the previous one is a duplicate."""

    def __init__(self) -> None:
        self.first: int | None = None
        self.last: int | None = None
        self.written = 0
        self.missing = 0
        self.duplicated = 0
        self.gaps = 0
        self.longest_gap = 0

    def add(self, frame: int) -> None:
        frame = int(frame)
        self.written += 1
        if self.last is None:
            self.first = self.last = frame
            return
        step = frame - self.last
        if step <= 0:
            self.duplicated += 1
            return
        if step > 1:
            self.missing += step - 1
            self.gaps += 1
            self.longest_gap = max(self.longest_gap, step - 1)
        self.last = frame

    @property
    def expected(self) -> int:
        return 0 if self.first is None else self.last - self.first + 1

    def custom_data(self) -> dict[str, str]:
        vals = {"expected_frames": self.expected, "written_frames": self.written,
                "missing_frames": self.missing, "duplicated_frames": self.duplicated,
                "gaps": self.gaps, "longest_gap_frames": self.longest_gap,
                "first_frame": -1 if self.first is None else self.first,
                "last_frame": -1 if self.last is None else self.last}
        return {KEY + k: str(v) for k, v in vals.items()}


@dataclass(frozen=True)
class TrafficIntegrity:
    """Frame counts of a bag's /traffic: recomputed from its messages, merged with what the
    recorder wrote (``recorded``) and what the replay said it published (``published``)."""

    expected: int
    written: int
    missing: int
    duplicated: int
    gaps: int
    longest_gap_frames: int
    published: int | None
    recorded: bool          # the recorder's own counts were in the metadata
    truncated: bool         # recovered after the writer died: the tail may be lost

    @property
    def lossy(self) -> bool:
        return self.missing > 0 or self.duplicated > 0

    def summary(self) -> str:
        pub = "unknown" if self.published is None else str(self.published)
        gap = (f" in {self.gaps} gap(s), longest {self.longest_gap_frames * FRAME_DT_S:.1f} s"
               if self.gaps else "")
        tail = ", truncated (writer died)" if self.truncated else ""
        return (f"/traffic frames: {self.expected} expected, {self.written} written, "
                f"{self.missing} missing{gap}, {self.duplicated} duplicated, "
                f"{pub} published{tail}")


def integrity(frames, custom_data: dict[str, str], truncated: bool = False) -> TrafficIntegrity:
    """Counts of the bag's /traffic ``frames`` (in log order), merged with its custom data.
    ``frames`` None: the recorder's counts alone."""
    def rec(name: str) -> int:
        try:
            return int(custom_data.get(KEY + name, "0"))
        except ValueError:
            return 0
    run = FrameContinuity()
    if frames is None:
        run.written, run.duplicated = rec("written_frames"), rec("duplicated_frames")
        run.missing, run.gaps = rec("missing_frames"), rec("gaps")
        run.longest_gap = rec("longest_gap_frames")
        if rec("written_frames"):
            run.first, run.last = rec("first_frame"), rec("last_frame")
    else:
        for f in frames:
            run.add(f)
    published = custom_data.get(PUBLISHED_KEY)
    published = int(published) if published and published.lstrip("-").isdigit() else None
    missing = max(run.missing, rec("missing_frames"))
    if published is not None:   # frames the replay sent beyond those that made it to the bag
        missing = max(missing, published - (run.written - run.duplicated))
    return TrafficIntegrity(
        expected=max(run.expected, published or 0), written=run.written, missing=missing,
        duplicated=max(run.duplicated, rec("duplicated_frames")),
        gaps=max(run.gaps, rec("gaps")),
        longest_gap_frames=max(run.longest_gap, rec("longest_gap_frames")),
        published=published, recorded=(KEY + "written_frames") in custom_data,
        truncated=truncated)


def gaps_error(path, info: TrafficIntegrity) -> DataError:
    return DataError(f"bag lost data: {info.summary()}; refused (pass --allow-gaps to use it "
                     "anyway)", path=str(path))


def check_single_source(snapshots, path) -> None:
    """DataError (one line) when a bag's snapshots come from several locations or time bases
    (two recordings or two replays mixed in one bag)."""
    if not snapshots:
        return
    locs: dict[str, int] = {}
    bases: list[float] = []
    for s in snapshots:
        locs[s.location] = locs.get(s.location, 0) + 1
        base = s.t_s - s.frame * FRAME_DT_S
        if not any(abs(base - b) <= TIME_BASE_TOL_S for b in bases):
            bases.append(base)
    if len(locs) > 1:
        what = ", ".join(f"{k or '(none)'} ({n} frames)" for k, n in sorted(locs.items()))
        raise DataError(f"bag mixes sources on /traffic: locations {what}; record one source "
                        "per bag", path=str(path))
    if len(bases) > 1:
        raise DataError(f"bag mixes sources on /traffic: {len(bases)} time bases (t - frame * "
                        f"0.1 s = {bases[0]:.3f} s, {bases[1]:.3f} s, ...); record one source "
                        "per bag", path=str(path))


def source_key(snapshots) -> tuple:
    """What identifies a recording: location, time base (ms), frame range, frames, rows."""
    s0 = snapshots[0]
    return (s0.location, round((s0.t_s - s0.frame * FRAME_DT_S) * 1000),
            min(s.frame for s in snapshots), max(s.frame for s in snapshots), len(snapshots),
            sum(len(s.id) for s in snapshots))


# ---- MCAP chunk CRCs --------------------------------------------------------------------------
def install_chunk_crcs(storage) -> None:
    """Make a rosbags MCAP writer store each chunk's CRC-32 (it writes 0, "not computed"), so
    a flipped bit inside a chunk is detected by us, by rosbags and by the mcap readers."""
    close_chunk = storage.close_chunk

    def close_with_crc() -> None:
        crc = zlib.crc32(storage.chunk.bio.getbuffer())
        n_before = len(storage.chunks)
        close_chunk()
        if len(storage.chunks) == n_before:
            return
        index = storage.chunks[-1].getbuffer()
        start = int.from_bytes(index[16:24], "little")   # ChunkIndex: chunk_start_offset
        here = storage.bio.tell()
        storage.bio.seek(start + 1 + 8 + 24)             # opcode, length, 3 x uint64
        storage.bio.write(crc.to_bytes(4, "little"))
        storage.bio.seek(here)
    storage.close_chunk = close_with_crc


def verify_chunks(path: str | Path) -> int:
    """Check every chunk's CRC in a bag's MCAP file(s); returns the number of chunks checked.

    DataError naming the file and the damaged chunk (index, log-time range) on a mismatch or a
    cut/garbled record. Cached per (file, size, mtime): readers call it freely."""
    path = Path(path)
    files = sorted(path.glob("*.mcap")) if path.is_dir() else [path]
    n = 0
    for f in files:
        st = f.stat()
        n += _verify_file(str(f), st.st_size, st.st_mtime_ns)
    return n


@lru_cache(maxsize=64)
def _verify_file(name: str, _size: int, _mtime: int) -> int:
    n = 0
    last_ok = "the file start"
    with open(name, "rb") as fh:
        try:
            for rec in StreamReader(fh, emit_chunks=True).records:
                if not isinstance(rec, Chunk):
                    continue
                n += 1
                span = (f"log time {rec.message_start_time / 1e9:.3f}-"
                        f"{rec.message_end_time / 1e9:.3f} s")
                data = rec.data if rec.compression == "" else None
                if data is None:
                    continue  # compressed chunks: the decompressing readers check those
                if rec.uncompressed_crc and zlib.crc32(data) != rec.uncompressed_crc:
                    raise DataError(f"chunk {n} ({span}) fails its CRC check: the bag is "
                                    "damaged", path=name)
                last_ok = f"chunk {n} ({span})"
        except DataError:
            raise
        except Exception as exc:
            raise DataError(f"damaged MCAP record after {last_ok} (chunk {n + 1}): "
                            f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}",
                            path=name) from None
    return n
