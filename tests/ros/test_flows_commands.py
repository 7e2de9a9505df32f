"""Documented commands that failed as written (issue 22): ``protocol --calibrate-mobil``, an
empty ``--data`` directory for ``protocol`` and ``closedloop`` (one line, exit 2, never the
cache of another directory), ``online --ego`` without weights (one line naming where ``train``
puts them), the ``--location`` lists (one list of known roads)."""
from __future__ import annotations

import re
import shutil
import sys

import pytest

from drivirl_nodes.core import ngsim
from drivirl_nodes.core.errors import DrivirlError
from drivirl_nodes.core.road import load_road
from tests.ros.flows_helpers import run, sandbox, script


def _one_error(res) -> str:
    lines = res.lines("error:")
    assert len(lines) == 1 and "Traceback" not in res.err, res.err[-3000:]
    return lines[0]


def test_protocol_calibrate_mobil_runs(tmp_path, i80_path):
    data = tmp_path / "data"
    data.mkdir()
    (data / i80_path.name).symlink_to(i80_path)
    res = run([sys.executable, "-m", "drivirl_nodes.pipeline.protocol_cli", "--calibrate-mobil",
               "--data", str(data), "--biases", "0.0", "1.0", "--right-biases", "0.0"],
              sandbox(tmp_path), 600)
    assert res.code == 0, res.err[-3000:]
    assert "AttributeError" not in res.err
    assert res.out.startswith("training windows: ") and "chosen: keep_lane_bias " in res.out


@pytest.mark.parametrize("cli", ["protocol_cli", "closed_loop_cli"])
def test_empty_data_dir_is_one_line_never_a_cache(tmp_path, cli, commonroad_paths):
    """``commonroad_paths`` warms the CommonRoad cache of the real data directory first: an
    empty directory must not be served from it."""
    assert commonroad_paths
    empty = tmp_path / "empty"
    empty.mkdir()
    res = run([sys.executable, "-m", f"drivirl_nodes.pipeline.{cli}", "--data", str(empty)],
              sandbox(tmp_path), 120)
    assert res.code == 2, res.err[-3000:]
    line = _one_error(res)
    assert str(empty) in line and "no i80 or commonroad data in the directory" in line, line
    assert "FileNotFoundError" not in res.err


def test_online_without_weights_points_at_the_training_runs(tmp_path, i80_path):
    env = sandbox(tmp_path)
    empty = tmp_path / "no_weights"
    empty.mkdir()
    cmd = script("online", "--source", i80_path, "--ego", "54", "--weights", empty, "--no-record")
    res = run(cmd, env, 120)
    assert res.code == 2, res.err[-3000:]
    line = _one_error(res)
    assert "no weights for ego 54" in line and "runs/NAME/weights" in line, line
    assert "config/weights/<" not in line
    trained = tmp_path / "runs" / "i80" / "weights"    # a training run's weights exist
    trained.mkdir(parents=True)
    shutil.copy(tmp_path / "config" / "weights" / "README.md", trained / "README.md")
    (trained / "general.yaml").write_text("placeholder: true\n")
    res = run(cmd, env, 120)
    assert res.code == 2
    assert "add --weights runs/i80/weights" in _one_error(res)


def test_location_lists_agree(tmp_path, i80_path):
    """The reader's and the road loader's "unknown location" messages name one list (the NGSIM
    sites with a road description), not "us-101, i-80, lankershim, peachtree" in one place and
    "i-80, us-101" in the other."""
    msgs = []
    for call in (lambda: ngsim.read_ngsim(i80_path, "lankershim"),
                 lambda: load_road("lankershim")):
        with pytest.raises(DrivirlError) as err:
            call()
        msgs.append(str(err.value))
    lists = [re.search(r"known: ([^)]*)\)", m).group(1) for m in msgs]
    assert lists[0] == lists[1] == "i-80, us-101", msgs


def test_online_existing_bag_name_is_refused_first(tmp_path, i80_path):
    env = sandbox(tmp_path)
    (tmp_path / "bags" / "old").mkdir(parents=True)
    res = run(script("online", "--source", i80_path, "--ego", "54", "--bag", "old"), env, 120)
    assert res.code == 2
    line = _one_error(res)
    assert "bags/old exists already" in line and "--force" in line, line
