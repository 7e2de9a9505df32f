"""Where the project's files live: one place instead of ``parents[N]`` arithmetic in every module.

Three cases, in this order:

* ``DRIVIRL_ROOT`` is set: that directory is the project root (``config/``, ``bags/``,
  ``reports/``, ``src/drivirl_msgs``).
* Running from a checkout (also through ``colcon build --symlink-install``, whose files resolve
  into ``src/``): the repository holding this file.
* Running from a plain ``colcon build`` install: read-only data (node parameters, roads, message
  definitions) from ``share/drivirl_nodes`` and ``share/drivirl_msgs``; what drivirl writes (bags,
  reports, weights learned by ``train``) goes below the working directory, the cache below
  ``$XDG_CACHE_HOME/drivirl``.
"""
from __future__ import annotations

import os
from pathlib import Path

_HERE = Path(__file__).resolve()


def _checkout_root() -> Path | None:
    """The repository root when this file lies in ``src/drivirl_nodes/drivirl_nodes/``."""
    root = _HERE.parents[3]
    return root if (root / "src" / "drivirl_nodes" / "package.xml").is_file() else None


def _install_share(package: str) -> Path:
    """``<prefix>/share/<package>``: the ament index when it knows the package, else the prefix of
    this install (``<prefix>/lib/pythonX.Y/site-packages/drivirl_nodes/paths.py``)."""
    try:   # deferred on purpose: only a ROS install has the ament index (a checkout needs none)
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory(package))
    except (ImportError, LookupError, ValueError, OSError):   # OSError: AMENT_PREFIX_PATH unset
        return _HERE.parents[4] / "share" / package


_ENV_ROOT = os.environ.get("DRIVIRL_ROOT")
_CHECKOUT = Path(_ENV_ROOT) if _ENV_ROOT else _checkout_root()
INSTALLED = _CHECKOUT is None
"""True when running from a plain (copying) install without a checkout or ``DRIVIRL_ROOT``."""

if _CHECKOUT is not None:
    PROJECT_ROOT = _CHECKOUT
    CONFIG_DIR = PROJECT_ROOT / "config"
    MSGS_DIR = PROJECT_ROOT / "src" / "drivirl_msgs" / "msg"
    _DEFAULT_CACHE = PROJECT_ROOT / "ros2_ws" / ".cache"
    WEIGHTS_DIR = CONFIG_DIR / "weights"
else:
    PROJECT_ROOT = Path.cwd()
    CONFIG_DIR = _install_share("drivirl_nodes") / "config"
    MSGS_DIR = _install_share("drivirl_msgs") / "msg"
    _DEFAULT_CACHE = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "drivirl"
    WEIGHTS_DIR = PROJECT_ROOT / "weights"
ROADS_DIR = CONFIG_DIR / "roads"
BAGS_DIR = PROJECT_ROOT / "bags"
REPORTS_DIR = PROJECT_ROOT / "reports"
CACHE_DIR = Path(os.environ.get("DRIVIRL_CACHE") or _DEFAULT_CACHE)
