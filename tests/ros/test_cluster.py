"""Training on a real Dask cluster: ``dask scheduler`` and ``dask worker`` processes on loopback.

- ``train --scheduler tcp://127.0.0.1:PORT`` with two workers writes weights bit-identical to
  the serial run of the same bag;
- a worker SIGKILLed mid-run (a driver job on it, another already finished): the scheduler
  reruns its job elsewhere and the weights are still bit-identical;
- a worker importing another drivirl_nodes version, or other code under the same version, is
  refused with one line (exit 2) naming the worker and both versions.
Every process is bounded (timeouts, the scheduler's idle timeout) and stopped at the end.
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")

from distributed import Client

import drivirl_nodes
from drivirl_nodes.core.reward import load_weights
from drivirl_nodes.pipeline import cluster, training
from tests.ros.helpers import wait_for

ROOT = Path(__file__).resolve().parents[2]
PKG = Path(drivirl_nodes.__file__).resolve().parent
DRIVERS = [1, 2, 4, 5, 7, 11]      # I-80 vehicles with enough clean-mode scenes
SEED = 3
IDLE_S = 600                       # a scheduler left behind by a killed test ends by itself
TRAIN_TIMEOUT_S = 600


@pytest.fixture(scope="module")
def serial_dir(i80_bag, tmp_path_factory) -> Path:
    """Weights files of the serial run (in this process) on the bag."""
    sources, labels = training.load_sources([i80_bag])
    cfg = training.make_config("clean", seed=SEED)
    run = training.train(sources, cfg, DRIVERS, scheduler="serial", progress=False, labels=labels)
    out = tmp_path_factory.mktemp("serial")
    training.write_weights(run.result, out)
    return out


def _weights(out: Path) -> dict[str, np.ndarray]:
    """Relative weights file path -> weights and feature scales (the summary aside)."""
    found = {}
    for f in sorted(out.rglob("*.yaml")):
        w = load_weights(f)
        found[f.relative_to(out).as_posix()] = np.concatenate([w.weights, w.feature_scales])
    return found


def _assert_same_weights(out: Path, serial: Path) -> None:
    a, b = _weights(out), _weights(serial)
    assert len(b) == len(DRIVERS) * 4 + 4 and set(a) == set(b)
    for name in b:
        assert np.array_equal(a[name], b[name]), name


def _train_cmd(bag: Path, address: str, out: Path, progress: bool = False) -> list[str]:
    return [sys.executable, str(ROOT / "ros2_ws" / "start_training.py"), "--bag", str(bag),
            "--scheduler", address, "--drivers", *map(str, DRIVERS), "--seed", str(SEED),
            "--out", str(out), "--no-driving",        # the paper's files: serial_dir's
            *([] if progress else ["--no-progress"])]


def test_train_on_external_scheduler_equals_serial(i80_bag, serial_dir, tmp_path):
    with cluster.LocalProcesses.start(2, idle_timeout_s=IDLE_S) as lp:
        assert lp.address.startswith("tcp://127.0.0.1:")
        res = subprocess.run(_train_cmd(i80_bag, lp.address, tmp_path / "w"), cwd=str(ROOT),
                             capture_output=True, text=True, timeout=TRAIN_TIMEOUT_S)
        assert all(p.poll() is None for p in lp.workers)
    assert res.returncode == 0, res.stderr
    assert f"{len(DRIVERS)} drivers, clean mode" in res.stdout and "on 2 worker(s)" in res.stdout
    _assert_same_weights(tmp_path / "w", serial_dir)
    assert all(p.poll() is not None for p in [lp.scheduler, *lp.workers])


def _driver_jobs_done(records: list[dict]) -> int:
    return sum(1 for r in records if str(r.get("key", "")).startswith("_driver_job"))


def test_worker_killed_mid_run_same_weights(i80_bag, serial_dir, tmp_path):
    with cluster.LocalProcesses.start(1, idle_timeout_s=IDLE_S) as lp:
        victim = lp.add_worker(nanny=False, name="victim")   # no nanny: it stays dead
        lp.wait_workers(2)
        with Client(lp.address, timeout=30) as mon:
            mon.get_task_stream()                  # installs the scheduler's task-stream record
            addr = next(a for a, w in mon.scheduler_info()["workers"].items()
                        if w["name"] == "victim")
            train = subprocess.Popen(_train_cmd(i80_bag, lp.address, tmp_path / "w"),
                                     cwd=str(ROOT), stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)
            lost: list[str] = []
            try:
                def mid_run() -> bool:     # one job done somewhere, one on the victim now
                    if train.poll() is not None:
                        return True         # ended (too early): fails just below
                    if _driver_jobs_done(mon.get_task_stream()) < 1:
                        return False
                    lost[:] = [str(k) for k in mon.processing().get(addr, ())
                               if str(k).startswith("_driver_job")]
                    return bool(lost)
                assert wait_for(mid_run, TRAIN_TIMEOUT_S, period_s=0.05) and lost, \
                    f"never mid-run (train exit {train.poll()})"
                victim.send_signal(signal.SIGKILL)
                assert victim.wait(timeout=10) == -signal.SIGKILL
                out, err = train.communicate(timeout=TRAIN_TIMEOUT_S)
            finally:
                if train.poll() is None:
                    train.kill()
                    train.wait(timeout=10)
            assert addr not in mon.scheduler_info()["workers"]
            ran = [(str(r["key"]), r["worker"]) for r in mon.get_task_stream()
                   if str(r["key"]) in lost]
            assert {k for k, _ in ran} == set(lost)
            assert any(w != addr for _, w in ran)     # the victim's job(s) ran again elsewhere
    assert train.returncode == 0, err
    _assert_same_weights(tmp_path / "w", serial_dir)


def _package_copy(tmp: Path, version: str | None = None, edit: str | None = None) -> Path:
    """A copy of drivirl_nodes with another ``__version__`` or one edited module (its parent
    directory goes first on a worker's PYTHONPATH)."""
    dst = tmp / "pkg" / "drivirl_nodes"
    shutil.copytree(PKG, dst, ignore=shutil.ignore_patterns("__pycache__"))
    if version is not None:
        init = dst / "__init__.py"
        text = init.read_text()
        assert f'__version__ = "{drivirl_nodes.__version__}"' in text
        init.write_text(text.replace(f'"{drivirl_nodes.__version__}"', f'"{version}"'))
    if edit is not None:
        with open(dst / edit, "a") as fh:
            fh.write("\n# edited on this worker only\n")
    return dst.parent


def _worker_env(pkg_parent: Path | None) -> dict[str, str]:
    """Our environment with the package copy first on PYTHONPATH; None: no PYTHONPATH at all
    (the venv's distributed without drivirl_nodes, which comes from the bootstrap's path)."""
    env = dict(os.environ)
    keep = [p for p in env.pop("PYTHONPATH", "").split(os.pathsep)
            if p and Path(p).resolve() != PKG.parent]
    if pkg_parent is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(pkg_parent), *keep])
    return env


@pytest.mark.parametrize("version,edit", [("0.0.1+other", None), (None, "core/irl.py"),
                                          (None, None)],
                         ids=["other-version", "other-code", "missing"])
def test_mismatched_worker_refused_with_one_line(i80_bag, tmp_path, version, edit):
    missing = version is None and edit is None
    pkg_parent = None if missing else _package_copy(tmp_path, version, edit)
    with cluster.LocalProcesses.start(0, idle_timeout_s=IDLE_S) as lp:
        lp.add_worker(env=_worker_env(pkg_parent))
        lp.wait_workers(1)
        t0 = time.monotonic()
        res = subprocess.run(_train_cmd(i80_bag, lp.address, tmp_path / "w"), cwd=str(ROOT),
                             capture_output=True, text=True, timeout=TRAIN_TIMEOUT_S)
    assert res.returncode == 2, res.stderr
    # the bag's own frame-count line ([drivirl] ...) comes first; the refusal is one error line
    lines = [ln for ln in res.stderr.splitlines() if ln.strip() and not ln.startswith("[drivirl]")]
    assert len(lines) == 1, res.stderr
    mine = cluster.package_identity()
    line = lines[0]
    assert line.startswith("error: worker tcp://127.0.0.1:") and f"this client has drivirl_nodes "\
        f"{mine}" in line
    if missing:
        assert "cannot run drivirl jobs (" in line and "No module named 'drivirl_nodes'" in line
    elif version:
        assert f"has drivirl_nodes {version} (code " in line
    else:
        theirs = line.split("has drivirl_nodes ", 1)[1].split(",", 1)[0]
        assert theirs.startswith(f"{mine.version} (code ") and mine.fingerprint not in theirs
    assert not (tmp_path / "w").exists()              # refused before any job ran
    assert time.monotonic() - t0 < TRAIN_TIMEOUT_S


def test_worker_with_only_drivirl_nodes_on_its_path_is_refused_at_connect(tmp_path):
    """A worker started with drivirl_nodes alone on its PYTHONPATH (the README's former
    recipe) imports the package but not drivirl_msgs, which the jobs need (bags): the connect
    check (``worker_identity``, run on each worker) fails there, so the client says it in one
    line instead of the first job's traceback (the message of that line: checked above)."""
    env = {"PATH": os.environ.get("PATH", ""), "HOME": str(tmp_path),
           "PYTHONPATH": str(PKG.parent)}
    code = "from drivirl_nodes.pipeline import cluster; print(cluster.worker_identity())"
    res = subprocess.run([sys.executable, "-c", code], env=env, cwd=str(tmp_path),
                         capture_output=True, text=True, timeout=120)
    assert res.returncode != 0 and "No module named 'drivirl_msgs'" in res.stderr, res.stderr
    ok = subprocess.run([sys.executable, "-c", code], cwd=str(tmp_path), capture_output=True,
                        text=True, timeout=120)      # the sourced install's environment: fine
    assert ok.returncode == 0 and str(cluster.package_identity()) in ok.stdout, ok.stderr


def test_readme_multi_machine_recipe_scheduler_without_drivirl(i80_bag, serial_dir, tmp_path):
    """README "Several machines", on loopback: the scheduler started the README's way
    (``ros2_ws/.venv/bin/dask scheduler ... --no-dashboard``) from an environment where
    drivirl_nodes cannot be imported, two workers that have it, ``train --scheduler`` from
    here: the scheduler never unpickles anything of drivirl; the weights equal the serial run's."""
    bare = _worker_env(None)
    probe = subprocess.run([sys.executable, "-c", "import drivirl_nodes"], env=bare,
                           cwd=str(tmp_path), capture_output=True, text=True, timeout=60)
    assert probe.returncode != 0 and "No module named 'drivirl_nodes'" in probe.stderr
    sfile = tmp_path / "scheduler.json"
    with open(tmp_path / "scheduler.log", "w") as slog:
        procs = [subprocess.Popen([cluster.dask_cli(), "scheduler", "--host", "127.0.0.1",
                                   "--port", "0", "--no-dashboard", "--dashboard-address",
                                   "127.0.0.1:0", "--scheduler-file", str(sfile),
                                   "--idle-timeout", f"{IDLE_S}s"], env=bare, cwd=str(tmp_path),
                                  stdout=subprocess.DEVNULL, stderr=slog)]
    try:
        assert wait_for(lambda: sfile.exists() and sfile.stat().st_size > 0, 60)
        address = __import__("json").loads(sfile.read_text())["address"]
        # one worker host as the README starts it: --nworkers 2 --nthreads 1 (two worker
        # processes under one command, as on a real host; one process start less than two
        # commands of one worker each)
        procs.append(subprocess.Popen(
            [cluster.dask_cli(), "worker", address, "--nthreads", "1", "--nworkers", "2",
             "--name", "host", "--no-dashboard", "--dashboard-address", "127.0.0.1:0",
             "--death-timeout", "60", "--local-directory", str(tmp_path)],
            cwd=str(tmp_path), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        with Client(address, timeout=60) as c:
            c.wait_for_workers(2, timeout=60)
        res = subprocess.run(_train_cmd(i80_bag, address, tmp_path / "w", progress=True),
                             cwd=str(ROOT), capture_output=True, text=True,
                             timeout=TRAIN_TIMEOUT_S)
        assert procs[0].poll() is None
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
    assert res.returncode == 0, res.stderr[-3000:]
    assert "Traceback" not in res.stderr and "ModuleNotFoundError" not in res.stderr
    assert "scenes + fits" in res.stderr             # the stage's progress bar
    assert "drivirl" not in (tmp_path / "scheduler.log").read_text().replace(
        str(tmp_path), "")                           # nothing of drivirl reached the scheduler
    _assert_same_weights(tmp_path / "w", serial_dir)
