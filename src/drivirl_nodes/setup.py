"""ament_python build of drivirl_nodes: the Python package, node entry points, config and roads.

``colcon build`` installs the node executables as ``lib/drivirl_nodes/<node>`` (what ``ros2 run``
looks for) and the node parameters and road descriptions under ``share/drivirl_nodes/config``.
"""
from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "drivirl_nodes"
# One entry per node: ``<executable> = drivirl_nodes.ros.nodes.<module>:main``. Adding a node is
# adding its module name here.
NODES = ("replay", "recorder", "forecaster", "planner", "trainer", "foxglove_bridge")

HERE = Path(__file__).resolve().parent
# ``config`` here is a symlink to the checkout's config/ (node parameters, roads): setuptools and
# colcon want data files relative to the package, from its source or its symlinked build dir.


def config_files(sub: str = "") -> list[str]:
    """``config/<sub>/*.yaml``, relative (weights are learned per dataset and not installed)."""
    files = glob(str(HERE / "config" / sub / "*.yaml"))
    return sorted(str(Path(p).relative_to(HERE)) for p in files)


setup(
    name=PACKAGE,
    version="0.3.0",
    packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", config_files()),
        (f"share/{PACKAGE}/config/roads", config_files("roads")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="drivirl maintainers",
    maintainer_email="maintainers@drivirl.dev",
    description="Personalized driving-behaviour modelling with max-ent IRL, as ROS 2 nodes",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [f"{n} = {PACKAGE}.ros.nodes.{n}:main" for n in NODES],
    },
)
