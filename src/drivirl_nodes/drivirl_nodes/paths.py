"""Where the project's files live: one place instead of ``parents[N]`` arithmetic in every module.

``DRIVIRL_ROOT`` overrides the project root (the checkout holding ``config/``, ``bags/``,
``src/drivirl_msgs``); by default it is found from this file's location in ``src/``.
"""
from __future__ import annotations

import os
from pathlib import Path

PROJECT_ROOT = Path(os.environ.get("DRIVIRL_ROOT") or Path(__file__).resolve().parents[3])
CONFIG_DIR = PROJECT_ROOT / "config"
ROADS_DIR = CONFIG_DIR / "roads"
WEIGHTS_DIR = CONFIG_DIR / "weights"
BAGS_DIR = PROJECT_ROOT / "bags"
REPORTS_DIR = PROJECT_ROOT / "reports"
MSGS_DIR = PROJECT_ROOT / "src" / "drivirl_msgs" / "msg"
CACHE_DIR = Path(os.environ.get("DRIVIRL_CACHE") or PROJECT_ROOT / "ros2_ws" / ".cache")
