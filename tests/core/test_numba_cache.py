"""numba keys a cached kernel on its own file only; drivirl's kernels inline kernels of other
modules, so the cache directory is named after a digest of every module compiled code depends on
(``core.numba_cache``). Checked here: which modules count, and that an edit of any of them, and
of no other, moves the cache."""
from __future__ import annotations

import shutil

from numba import config as numba_config

from drivirl_nodes.core import kernels, numba_cache

CORE = numba_cache.KERNEL_MODULES[0].parent


def names(modules) -> set[str]:
    return {p.name for p in modules}


def test_every_compiled_module_and_its_constants_count():
    got = names(numba_cache.KERNEL_MODULES)
    compiled = {p.name for p in CORE.glob("*.py")
                if p.name != "numba_cache.py" and "from numba import" in p.read_text()}
    assert compiled <= got
    # the rollout's pieces, the layout they share and the IDM they inline
    assert {"kernels.py", "lane_kernels.py", "polynomial_kernels.py", "control_kernels.py",
            "neighbour_kernels.py", "feature_kernels.py", "kernel_layout.py", "idm.py"} <= got
    assert "ngsim.py" not in got and "numba_cache.py" not in got


def test_cache_directory_is_the_digest_of_this_tree():
    assert numba_cache.kernel_digest(numba_cache.kernel_modules()) == numba_cache.DIGEST
    assert numba_cache.DIGEST in numba_config.CACHE_DIR
    assert kernels.rollout_all._cache._cache_path.startswith(numba_config.CACHE_DIR)


def test_an_edit_of_an_inlined_module_moves_the_cache(tmp_path):
    tree = tmp_path / "core"
    shutil.copytree(CORE, tree, ignore=shutil.ignore_patterns("__pycache__"))
    before = numba_cache.kernel_digest(numba_cache.kernel_modules(tree))
    assert before == numba_cache.DIGEST
    for name, moves in (("ngsim.py", False), ("feature_kernels.py", True),
                        ("kernel_layout.py", True)):
        p = tree / name
        original = p.read_text()
        p.write_text(original + "\n# an edit\n")
        after = numba_cache.kernel_digest(numba_cache.kernel_modules(tree))
        assert (after != before) is moves, name
        p.write_text(original)
