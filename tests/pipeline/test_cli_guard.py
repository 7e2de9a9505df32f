"""One place for how a command ends: bad input is one ``error:`` line and exit 2, Ctrl-C (and
SIGTERM) one ``[drivirl] interrupted`` line naming the signal and the stage and exit 130; a
normal return passes through and any other exception is not swallowed."""
from __future__ import annotations

import os
import signal

import pytest

from drivirl_nodes.core.errors import ConfigError, DataError
from drivirl_nodes.pipeline.cli_guard import CliGuard, guarded_cli


@guarded_cli("demo stopped, nothing written")
def demo(what: str) -> int:
    if what == "bad":
        raise DataError("no vehicle 7", path="rows.csv", line=12, column="Vehicle_ID")
    if what == "stop":
        raise KeyboardInterrupt
    if what == "bug":
        raise ZeroDivisionError("a bug is a traceback, not an exit code")
    return 0


def test_a_command_ends_with_one_line_and_its_exit_code(capsys) -> None:
    assert demo("fine") == 0
    assert capsys.readouterr().err == ""
    assert demo("bad") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and "rows.csv" in err, err
    assert demo("stop") == 130
    assert capsys.readouterr().err == "\n[drivirl] interrupted (SIGINT): demo stopped, " \
                                      "nothing written\n"
    with pytest.raises(ZeroDivisionError):
        demo("bug")


def test_the_interrupted_line_names_the_stage_and_a_late_count(capsys) -> None:
    n = [0]
    with CliGuard(lambda: f"stopped after {n[0]} messages", newline=False) as cmd:
        cmd.stage = "training (clean mode)"
        n[0] = 41
        raise KeyboardInterrupt
    assert cmd.exit_code == 130
    assert capsys.readouterr().err == ("[drivirl] interrupted (SIGINT) while training (clean "
                                       "mode): stopped after 41 messages\n")
    with CliGuard("x") as cmd:
        raise ConfigError("--rate must be >= 0", field="rate")
    assert cmd.exit_code == 2 and capsys.readouterr().err.startswith("error: ")


def test_sigterm_stops_like_ctrl_c_and_says_so(capsys) -> None:
    before = signal.getsignal(signal.SIGTERM)
    with CliGuard("stopped") as cmd:
        os.kill(os.getpid(), signal.SIGTERM)
        raise AssertionError("SIGTERM did not stop the command")
    assert cmd.exit_code == 130
    assert "[drivirl] interrupted (SIGTERM): stopped" in capsys.readouterr().err
    assert signal.getsignal(signal.SIGTERM) is before            # restored after the guard
