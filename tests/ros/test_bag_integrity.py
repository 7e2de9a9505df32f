"""Bags never lose or mix data silently: frame counts in the metadata, gaps refused (exit 2, one
line) unless --allow-gaps, mixed sources refused, duplicate bags used once, flipped bits found
by the chunk CRCs, and a recorder killed mid-replay reported as incomplete but recoverable.

Every bag here is a real MCAP bag: recorded over DDS by the recorder node from the real I-80
minute, or rewritten from such a recording (dropping frames = what a lossy recorder leaves).
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")

from mcap.reader import make_reader
from rosbags.rosbag2 import Reader

from drivirl_nodes.core.errors import DataError
from drivirl_nodes.io import bagcheck, bagio
from drivirl_nodes.io import conversions as cv
from drivirl_nodes.pipeline import sources, training
from drivirl_nodes.ros import launch
from tests.ros.helpers import wait_for, write_messages

ROOT = Path(__file__).resolve().parents[2]
SNAP = bagio.SNAPSHOT_TYPE


def _copy(bag: Path, out: Path, keep=lambda frame: True) -> Path:
    """Rewrite ``bag`` into ``out`` (all topics, raw CDR), keeping /traffic frames ``keep``."""
    reader = bagio.open_reader(bag)
    try:
        with bagio.BagWriter(out) as w:
            for conn, t, raw in reader.messages():
                if conn.topic == "/traffic" and \
                        not keep(reader.deserialize(raw, conn.msgtype).frame):
                    continue
                w.add_topic(conn.topic, conn.msgtype)
                w.write(conn.topic, t, raw)
    finally:
        reader.close()
    return out


def _cmd(script: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "ros2_ws" / script), *args],
                          capture_output=True, text=True, timeout=300)


def _one_error_line(res: subprocess.CompletedProcess) -> str:
    errors = [ln for ln in res.stderr.splitlines() if ln.startswith("error: ")]
    assert res.returncode == 2 and len(errors) == 1, res.stderr[-2000:]
    assert "Traceback" not in res.stderr
    return errors[0]


def test_recorder_writes_frame_counts(i80_bag, i80_path):
    data = bagio.custom_data(i80_bag)
    n = len(sources.load_source(i80_path).tracks.by_frame()[1])
    assert data["drivirl.traffic.written_frames"] == str(n)
    assert data["drivirl.traffic.expected_frames"] == str(n)
    assert data["drivirl.replay.published_frames"] == str(n)
    assert data["drivirl.traffic.missing_frames"] == "0"
    assert data["drivirl.traffic.duplicated_frames"] == "0"
    info = bagio.read_traffic(i80_bag).integrity
    assert not info.lossy and info.recorded and info.published == n


def test_gaps_refused_by_train_and_report_unless_allowed(i80_bag, tmp_path):
    gap = _copy(i80_bag, tmp_path / "gap", keep=lambda f: not 100 <= f < 150)
    with pytest.raises(DataError) as ei:
        training.load_bag(gap)
    msg = str(ei.value)
    assert "50 missing in 1 gap(s), longest 5.0 s" in msg and "--allow-gaps" in msg
    assert "\n" not in msg and str(gap) in msg
    assert training.load_bag(gap, allow_gaps=True).integrity.missing == 50
    for script in ("start_training.py", "start_report.py"):
        line = _one_error_line(_cmd(script, "--bag", str(gap), "--scheduler", "serial"))
        assert "50 missing" in line and str(gap) in line
    ok = _cmd("start_training.py", "--bag", str(gap), "--allow-gaps", "--scheduler", "serial",
              "--drivers", "1", "--variants", "proposed", "--min-scenes", "2", "--no-progress",
              "--out", str(tmp_path / "weights"))
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert "50 missing" in ok.stderr and (tmp_path / "weights" / "general.yaml").exists()
    # the trainer node: the same one line unless its allow_gaps parameter is set
    params = {"bags": [str(gap)], "scheduler": "serial", "drivers": ["1"],
              "variants": ["proposed"], "min_scenes": 2, "progress": False, "linger_s": 0.0}
    node = subprocess.run(launch.node_command("trainer", {**params,
                                                          "out_dir": str(tmp_path / "n")}),
                          capture_output=True, text=True, timeout=120)
    last = node.stderr.strip().splitlines()[-1]
    assert node.returncode == 2 and last.startswith("error: ") and "50 missing" in last, \
        node.stderr[-2000:]
    node = subprocess.run(launch.node_command("trainer", {**params, "allow_gaps": True,
                                                          "out_dir": str(tmp_path / "n2")}),
                          capture_output=True, text=True, timeout=120)
    assert node.returncode == 0 and (tmp_path / "n2" / "general.yaml").exists(), \
        node.stderr[-2000:]


def test_mixed_sources_refused(tmp_path, i80_path):
    i80 = cv.snapshots_from_tracks(sources.load_source(i80_path).tracks)[:50]
    syn = cv.snapshots_from_tracks(sources.load_source(None).tracks)[:50]

    def bag(name, snaps, shift_s=0.0):
        """Snapshots in one bag; the second half's clock shifted by ``shift_s``."""
        items = []
        for i, s in enumerate(snaps):
            m = cv.snapshot_to_msg(s)
            t = s.t_s + (shift_s if i >= len(snaps) // 2 else 0.0)
            m.header.stamp = cv.stamp_from_seconds(t)
            items.append(("/traffic", SNAP, int(t * 1e9), m))
        return write_messages(tmp_path / name, items)
    two_locations = bag("locations", i80[:25] + syn[25:])
    two_bases = bag("bases", i80, shift_s=3600.0)
    for path, phrase in ((two_locations, "locations i-80 (25 frames), us-101 (25 frames)"),
                         (two_bases, "2 time bases")):
        with pytest.raises(DataError) as ei:
            training.load_bag(path, allow_gaps=True)
        msg = str(ei.value)
        assert "bag mixes sources on /traffic" in msg and phrase in msg and "\n" not in msg, msg
    assert "mixes sources" in _one_error_line(_cmd("start_training.py", "--bag",
                                                   str(two_locations), "--scheduler", "serial"))


def test_duplicate_bags_used_once_overlaps_refused(i80_bag, tmp_path, capsys):
    same = tmp_path / "same"
    shutil.copytree(i80_bag, same)
    srcs, labels = training.load_sources([i80_bag, same])
    assert len(srcs) == 1 and len(labels) == 1
    assert "holds the same recording" in capsys.readouterr().err
    head = _copy(i80_bag, tmp_path / "head", keep=lambda f: f < 300)
    with pytest.raises(DataError) as ei:
        training.load_sources([i80_bag, head])
    assert "the same source (i-80) in frames 0-299" in str(ei.value)
    line = _one_error_line(_cmd("start_training.py", "--bag", str(i80_bag), "--bag", str(head),
                                "--scheduler", "serial"))
    assert "give each recording once" in line


def _chunks(mcap: Path):
    with open(mcap, "rb") as fh:
        return make_reader(fh).get_summary().chunk_indexes


def test_bit_flip_in_a_chunk_is_detected_and_named(i80_bag, tmp_path):
    mcap = next(i80_bag.glob("*.mcap"))
    chunks = _chunks(mcap)
    assert len(chunks) >= 3
    with open(mcap, "rb") as fh:   # undamaged: every reader opens it, CRCs checked
        n = sum(1 for _ in make_reader(fh, validate_crcs=True).iter_messages())
    with Reader(i80_bag) as r:
        assert sum(1 for _ in r.messages()) == n
    assert bagcheck.verify_chunks(i80_bag) == len(chunks)
    for k in (0, len(chunks) // 2):
        bad = tmp_path / f"flip{k}"
        shutil.copytree(i80_bag, bad)
        f = next(bad.glob("*.mcap"))
        ci = chunks[k]
        pos = ci.chunk_start_offset + ci.chunk_length - 200   # inside the chunk's records
        data = bytearray(f.read_bytes())
        data[pos] ^= 0x10
        f.write_bytes(bytes(data))
        with pytest.raises(DataError) as ei:
            bagio.read_snapshots(bad)
        msg = str(ei.value)
        assert f"chunk {k + 1} (log time" in msg and "fails its CRC check" in msg, msg
        with pytest.raises(DataError, match=f"chunk {k + 1} "):
            training.load_bag(bad)


def _recorder_child(parent: int) -> int | None:
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")
        except OSError:
            continue
        is_recorder = b"drivirl_nodes.ros.nodes.recorder" in cmd or \
            b"lib/drivirl_nodes/recorder" in cmd            # module or installed entry point
        if int(stat[1]) == parent and is_recorder:
            return int(pid)
    return None


def test_recorder_killed_mid_replay_reported_incomplete_recoverable(tmp_path, i80_path):
    proc = subprocess.Popen([sys.executable, str(ROOT / "ros2_ws" / "start_replay.py"),
                             "--source", str(i80_path), "--rate", "5", "--bag", "killed",
                             "--bags-dir", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert wait_for(lambda: _recorder_child(proc.pid) is not None, 30.0)
        mcap = tmp_path / "killed" / "killed.mcap"
        assert wait_for(lambda: mcap.exists() and mcap.stat().st_size > 200_000, 40.0)
        os.kill(_recorder_child(proc.pid), signal.SIGKILL)
        t_kill = time.monotonic()
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert time.monotonic() - t_kill < 30.0, "the replay noticed within its stall timeout"
    assert proc.returncode != 0
    # whoever notices first says so: the replay (stalled acks) or the supervisor (dead node)
    assert ("recorder stopped acknowledging" in err or "recorder is gone" in err
            or "node recorder ended (killed by SIGKILL)" in err), err
    assert "INCOMPLETE" in err and "recoverable" in err and "no bag was written" not in err
    rec = tmp_path / "killed.recovered"
    assert (rec / "metadata.yaml").exists(), err
    data = bagio.custom_data(rec)
    written = int(data["drivirl.traffic.written_frames"])
    assert 0 < written < 600 and data["drivirl.traffic.missing_frames"] == "0"
    assert data["drivirl.truncated"] == "true"
    assert f"/traffic frames: {written} expected, {written} written" in out + err
