"""Where numba caches the compiled kernels, and what a start-up warm-up did.

numba keys a cached kernel on its own source file only, but a kernel inlines (and links) the
kernels it calls from other modules: after an edit of ``lane_kernels.py`` the cached
``kernels.rollout_all`` would still hold the old lane code. So the cache directory is named
after a digest of every core module that defines compiled code or that such a module imports
(``KERNEL_MODULES``): an edit of any of them starts a fresh cache, an unchanged tree loads
from disk. Every module with cached kernels imports this one before it defines them (numba reads the
directory when a kernel is decorated). The directory: ``__pycache__/numba-<digest>`` beside these
sources, or, where the package is read-only, below drivirl's cache; under ``$NUMBA_CACHE_DIR`` when
that is set.
"""
from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass
from pathlib import Path

from numba import config as numba_config

from drivirl_nodes.paths import CACHE_DIR

_HERE = Path(__file__).resolve().parent
_COMPILED = re.compile(r"^(?:from numba import|import numba)", re.M)
_RELATIVE = re.compile(r"^from \.(\w*) import ([\w, ()]+)", re.M)


def kernel_modules(folder: Path = _HERE) -> tuple[Path, ...]:
    """The modules of ``folder`` that define compiled code (they import numba) and, transitively,
    the sibling modules they import (their constants are compiled in too), sorted."""
    texts = {p.stem: p.read_text() for p in folder.glob("*.py") if p.name != Path(__file__).name}
    todo = [m for m, t in texts.items() if _COMPILED.search(t)]
    seen: set[str] = set()
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        seen.add(m)
        for module, names in _RELATIVE.findall(texts[m]):
            deps = [module] if module else [n.strip(" ()").split(" ")[0] for n in names.split(",")]
            todo += [d for d in deps if d in texts]
    return tuple(folder / f"{m}.py" for m in sorted(seen))


def kernel_digest(modules: tuple[Path, ...]) -> str:
    """A short digest of the modules' names and bytes."""
    h = hashlib.sha256()
    for p in modules:
        h.update(p.name.encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()[:16]


KERNEL_MODULES = kernel_modules()
DIGEST = kernel_digest(KERNEL_MODULES)


def _cache_dir() -> Path:
    user = os.environ.get("NUMBA_CACHE_DIR")
    if user:
        return Path(user) / f"drivirl-{DIGEST}"
    if os.access(_HERE, os.W_OK):
        return _HERE / "__pycache__" / f"numba-{DIGEST}"
    return CACHE_DIR / "numba" / DIGEST          # the package dir is read-only here


numba_config.CACHE_DIR = str(_cache_dir())


@dataclass(frozen=True)
class WarmUp:
    """What a start-up warm-up did: which kernels, wall time [s] and how many kernel versions
    numba compiled (cold cache) or loaded from its on-disk cache."""

    what: str
    seconds: float
    compiled: int
    loaded: int

    def __str__(self) -> str:
        return (f"{self.what} kernels ready in {self.seconds * 1e3:.0f} ms "
                f"({self.compiled} compiled, {self.loaded} loaded from numba's cache)")


def warm_up_result(what: str, seconds: float, functions) -> WarmUp:
    """The WarmUp of ``functions`` (numba dispatchers) after they have run once."""
    return WarmUp(what, seconds,
                  sum(sum(f.stats.cache_misses.values()) for f in functions),
                  sum(sum(f.stats.cache_hits.values()) for f in functions))
