"""Nothing is ever lost or misattributed by a documented flow (issue 22): bag names behave like
``ros2 bag record -o`` (an existing one refused with one line, exit 2, unless --force, which
replaces it only after the new recording succeeded; a bag another run made under the same name
is never deleted or replaced; a forced re-record stopped by Ctrl-C keeps the old bag), Ctrl-C
leaves nothing half-written and
exits 130 with one line, and a recovered bag keeps its source and the replay's count. Real
startup scripts, real node processes over DDS, real bags."""
from __future__ import annotations

import importlib.util
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest

pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")

from drivirl_nodes.core.errors import DrivirlError
from drivirl_nodes.io import bagcheck, bagio
from drivirl_nodes.ros import launch
from tests.ros.flows_helpers import (
    WS,
    hidden_leftovers,
    interrupt_when,
    run,
    sandbox,
    script,
)


def _first_bar(text: str) -> bool:     # the first progress bar (old name: drivers)
    return bool(re.search(r"(scenes \+ fits|drivers): ", text))


def _custom(bag: Path) -> dict[str, str]:
    return bagio.custom_data(bag)


@pytest.fixture(scope="module")
def box(tmp_path_factory, i80_bag):
    """A sandbox project root holding one recorded bag, ``bags/old`` (a copy of the I-80 bag)."""
    root = tmp_path_factory.mktemp("flows_root")
    env = sandbox(root)
    (root / "bags").mkdir()
    shutil.copytree(i80_bag, root / "bags" / "old")
    return root, env


def _old_intact(root: Path, original: Path) -> None:
    assert (root / "bags" / "old" / "metadata.yaml").read_bytes() == \
        (original / "metadata.yaml").read_bytes()
    assert hidden_leftovers(root / "bags") == []


def test_replay_existing_bag_name_is_refused_with_one_line(box, i80_bag):
    root, env = box
    res = run(script("replay", "--bag", "old", "--duration", "1"), env, 60)
    assert res.code == 2, res.err
    lines = res.lines("error:")
    assert len(lines) == 1 and "Traceback" not in res.err, res.err
    assert f"bag {root / 'bags' / 'old'} exists already" in lines[0] and "--force" in lines[0]
    assert "recorded" not in res.out and "/traffic frames" not in res.out   # no old summary
    _old_intact(root, i80_bag)


def test_train_data_existing_name_never_deletes_or_reuses_the_old_bag(box, i80_bag, i80_path,
                                                                      tmp_path):
    root, env = box
    bad = tmp_path / "bad.csv"
    bad.write_text("not,an,ngsim,file\n")
    for source in (bad, i80_path):                # a bad source, then a good one: both refused
        res = run(script("training", "--data", source, "--name", "old"), env, 60)
        assert res.code == 2, res.err
        lines = res.lines("error:")
        assert len(lines) == 1 and "exists already" in lines[0], res.err
        assert "recorded" not in res.out
        _old_intact(root, i80_bag)


def test_force_replaces_the_bag_only_after_the_new_recording_succeeded(tmp_path, i80_path):
    env = sandbox(tmp_path)
    env.pop("DRIVIRL_DATA", None)                 # the first recording: the synthetic default
    first = run(script("replay", "--bag", "b", "--rate", "0", "--duration", "2"), env, 120)
    assert first.code == 0, first.err
    bag = tmp_path / "bags" / "b"
    before = (bag / "metadata.yaml").read_bytes()
    assert _custom(bag)["drivirl.synthetic"] == "true"
    bad = tmp_path / "bad.csv"
    bad.write_text("1,2,3\n")                     # the replay node refuses it: exit 2
    res = run(script("replay", "--bag", "b", "--force", "--source", bad), env, 120)
    assert res.code == 2 and len(res.lines("error:")) == 1, res.err
    assert (bag / "metadata.yaml").read_bytes() == before      # the old bag, untouched
    assert hidden_leftovers(tmp_path / "bags") == []
    res = run(script("replay", "--bag", "b", "--force", "--source", i80_path, "--rate", "0",
                     "--duration", "3"), env, 120)
    assert res.code == 0, res.err
    assert _custom(bag)["drivirl.synthetic"] == "false"         # replaced by the new one
    assert _custom(bag)[bagcheck.PUBLISHED_KEY] == "30"
    # recorded under a temporary name, its files are named after the bag (`bag info`: Files)
    assert [p.name for p in bag.iterdir() if p.suffix == ".mcap"] == ["b.mcap"]
    assert len(bagio.read_snapshots(bag)) == 30
    assert hidden_leftovers(tmp_path / "bags") == []


def _start_replay():
    """ros2_ws/start_replay.py as a module (its ``finish``: what happens to a recording)."""
    spec = importlib.util.spec_from_file_location("start_replay", WS / "start_replay.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_another_runs_bag_of_the_same_name_is_never_deleted(box, i80_bag, tmp_path, capsys):
    """Two runs given one new name at once both pass the name check; the second's recorder
    then refuses the first's bag (exit 2), or the second is stopped before its recorder made
    anything: neither removes the bag it did not make (it used to: ``rmtree`` of the name).
    ``train --data`` records under a temporary name: the later run never replaces the bag
    the other run finished meanwhile (no --force), its own recording dropped. A forced
    re-record that does not complete (Ctrl-C) drops only its temporary bag."""
    root, _env = box
    old = root / "bags" / "old"
    finish = _start_replay().finish
    token = launch.recording_token()
    for rc, rec_rc in ((2, 2), (130, 130), (2, 0)):
        assert finish(old, old, rc, rec_rc, token) == rc
        _old_intact(root, i80_bag)
    mine = tmp_path / "mine"               # a stop before the first frame, by this run's own
    with bagio.BagWriter(mine, {launch.RECORDING_KEY: token}):      # recorder: removed
        pass
    assert finish(mine, mine, 130, 130, token) == 130 and not mine.exists()
    # a forced re-record (under a temporary name) stopped by Ctrl-C, before or after its first
    # frame: the temporary bag goes, the old one stays, and the line says so
    empty = tmp_path / ".old.partial-2"
    with bagio.BagWriter(empty, {launch.RECORDING_KEY: token}):
        pass
    assert finish(empty, old, 130, 130, token) == 130 and not empty.exists()
    assert f"nothing was recorded; {old} was left as it was" in capsys.readouterr().err
    tmp = tmp_path / ".old.partial-1"
    shutil.copytree(i80_bag, tmp)
    assert launch.settle_bag(tmp, old, 130) == 130 and not tmp.exists()
    assert f"the new recording did not complete (exit 130): {old} was left as it was" in \
        capsys.readouterr().err
    _old_intact(root, i80_bag)
    shutil.copytree(i80_bag, tmp)
    with pytest.raises(DrivirlError, match="appeared while this run recorded"):
        launch.finish_bag(tmp, old, force=False)
    _old_intact(root, i80_bag)
    assert tmp.is_dir()                    # the caller drops it (train --data: drop_bag)
    launch.finish_bag(tmp, tmp_path / "new", force=False)
    assert (tmp_path / "new" / "metadata.yaml").exists() and not tmp.exists()


def test_ctrl_c_during_train_recording_leaves_no_bag_and_exits_130(tmp_path, i80_path):
    env = sandbox(tmp_path)
    bags = tmp_path / "bags"

    def recording(_text: str) -> bool:     # the temporary bag has its first closed chunk
        return any(f.stat().st_size > 0 for f in bags.glob(".x.partial-*/*.mcap"))
    res = interrupt_when(script("training", "--data", i80_path, "--name", "x"), env,
                         recording, tmp_path)
    assert res.code == 130, res.err[-3000:]
    assert "Traceback" not in res.err, res.err[-3000:]
    lines = res.lines("[drivirl] interrupted")
    assert len(lines) == 1 and "while recording" in lines[0], res.err[-3000:]
    assert list(bags.iterdir()) == []            # no empty or partial bag: the next run works
    assert not (tmp_path / "runs").exists()


def test_ctrl_c_during_training_writes_no_weights_and_exits_130(tmp_path, i80_bag):
    env = sandbox(tmp_path)
    res = interrupt_when(script("training", "--bag", i80_bag, "--name", "t", "--scheduler",
                                "serial", "--drivers", "1", "2", "4", "5"), env,
                         _first_bar, tmp_path)
    assert res.code == 130, res.err[-3000:]
    assert "Traceback" not in res.err
    assert len(res.lines("[drivirl] interrupted")) == 1, res.err[-3000:]
    assert not (tmp_path / "runs" / "t").exists()
    assert hidden_leftovers(tmp_path / "runs") == []


def test_ctrl_c_during_report_writes_no_report_and_exits_130(tmp_path, i80_bag):
    env = sandbox(tmp_path)
    res = interrupt_when(script("report", "--bag", i80_bag, "--name", "r", "--modes", "clean",
                                "--workers", "1", "--drivers", "1", "2", "4", "5"), env,
                         _first_bar, tmp_path)
    assert res.code == 130, res.err[-3000:]
    assert "Traceback" not in res.err
    assert len(res.lines("[drivirl] interrupted")) == 1, res.err[-3000:]
    assert not (tmp_path / "reports" / "r").exists()
    assert hidden_leftovers(tmp_path / "reports") == []


def test_ctrl_c_replay_bag_keeps_the_published_count(tmp_path, i80_path):
    env = sandbox(tmp_path)
    res = interrupt_when(script("replay", "--source", i80_path, "--rate", "2", "--bag", "c"),
                         env, lambda text: re.search(r"frame \d+/\d+ sim", text), tmp_path)
    assert res.code == 130, res.err[-3000:]
    assert "Traceback" not in res.err
    data = _custom(tmp_path / "bags" / "c")
    written = int(data["drivirl.traffic.written_frames"])
    assert written >= 50 and data[bagcheck.PUBLISHED_KEY] == str(written), data
    assert data["drivirl.traffic.missing_frames"] == "0"


def test_ctrl_c_before_the_first_frame_leaves_no_empty_bag(tmp_path, i80_path):
    env = sandbox(tmp_path)
    res = interrupt_when(script("replay", "--source", i80_path, "--bag", "e"), env,
                         lambda text: "recording to" in text, tmp_path)
    assert res.code == 130, res.err[-3000:]
    assert "Traceback" not in res.err
    assert not (tmp_path / "bags" / "e").exists(), list((tmp_path / "bags").iterdir())
    assert hidden_leftovers(tmp_path / "bags") == []


def test_recovered_bag_keeps_source_and_published_count(tmp_path):
    """The recorder dies by SIGKILL after the replay finished: the recovery carries the
    recorder's custom data (source, smoothing) and the replay's published count."""
    rec = launch.start("recorder", {"bag_name": "k", "bags_dir": str(tmp_path),
                                    "metadata": ["drivirl.source=synthetic-test"]},
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        rep = subprocess.run(launch.node_command("replay", {
            "rate": 0.0, "duration_s": 3.0, "wait_for_subscribers": 1, "markers_hz": 0.0}),
            capture_output=True, text=True, timeout=120)
        assert rep.returncode == 0, rep.stderr
        side = tmp_path / "k" / bagio.CUSTOM_SIDECAR
        t_end = time.monotonic() + 10
        while bagcheck.PUBLISHED_KEY not in side.read_text() and time.monotonic() < t_end:
            time.sleep(0.05)
        rec.send_signal(signal.SIGKILL)
        rec.wait(timeout=10)
    finally:
        launch.stop([rec])
    assert not (tmp_path / "k" / "metadata.yaml").exists()
    out = bagio.recover_bag(tmp_path / "k")
    data = _custom(out)
    assert data["drivirl.source"] == "synthetic-test"
    assert data[bagcheck.PUBLISHED_KEY] == "30"
    info = bagio.read_traffic(tmp_path / "k").integrity
    assert info.published == 30
