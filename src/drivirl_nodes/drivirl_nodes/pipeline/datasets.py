"""Where the real NGSIM-derived data lives, and unpacking of its archives to a local cache.

The data directory comes from ``DRIVIRL_DATA`` (or an explicit path). Archives (``.tar.xz``)
are unpacked once into ``ros2_ws/.cache/data/`` (git-ignored). Nothing here is committed.
"""
from __future__ import annotations

import fcntl
import hashlib
import os
import tarfile
from pathlib import Path

from drivirl_nodes.paths import CACHE_DIR, PROJECT_ROOT  # noqa: F401

I80_FILE = "i80_0400-0415_smoothed_2hz_first60s.csv.gz"
COMMONROAD_ARCHIVE = "commonroad_USA_US101_T-1_scenarios.tar.xz"


def data_dir(path: str | os.PathLike | None = None) -> Path | None:
    """The data directory: ``path`` if given, else ``$DRIVIRL_DATA``, else None."""
    p = path if path is not None else os.environ.get("DRIVIRL_DATA")
    if not p:
        return None
    p = Path(p).expanduser().resolve()
    return p if p.is_dir() else None


def i80_file(root: Path) -> Path:
    """The I-80 first-minute raw 18-column file (gzipped CSV, no header)."""
    return root / I80_FILE


def _unpack(archive: Path) -> Path:
    """The unpacked archive; one process unpacks under an flock, concurrent ones (parallel
    tests, two runs on a fresh cache) wait for it instead of reading half-written files."""
    tag = hashlib.sha256(str(archive.resolve()).encode()).hexdigest()[:8]   # one per archive
    out = CACHE_DIR / "data" / f"{archive.name.split('.tar')[0]}-{tag}"
    stamp = out / ".unpacked"
    if stamp.exists():
        return out
    out.mkdir(parents=True, exist_ok=True)
    with open(out.parent / f"{out.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not stamp.exists():
            with tarfile.open(archive) as tf:
                tf.extractall(out, filter="data")
            stamp.write_text(str(archive.stat().st_mtime))
    return out


def commonroad_files(root: Path, first_variant_only: bool = True) -> list[Path]:
    """The CommonRoad US-101 T-1 scenario XML files, unpacked to the cache.

    With ``first_variant_only`` one file per map id (variants repeat the same obstacles).
    """
    archive = root / COMMONROAD_ARCHIVE
    if not archive.is_file():   # never the cache of another directory's archive
        return []
    files = sorted(_unpack(archive).rglob("*.xml"))
    if not first_variant_only:
        return files
    seen: dict[str, Path] = {}
    for f in files:  # USA_US101-<map>_<variant>_T-1.xml
        stem = f.stem.split("_T-")[0]
        map_id = stem.rsplit("_", 1)[0]
        seen.setdefault(map_id, f)
    return sorted(seen.values())
