"""How every drivirl command ends on bad input or a stop signal, in one place.

Bad input (a ``DrivirlError``: wrong path, unknown driver, unreadable row) is one
``error: <what, where>`` line on stderr and exit 2, never a traceback. Ctrl-C (and SIGTERM,
raised as the same ``KeyboardInterrupt`` while the guard is on) is one ``[drivirl]
interrupted (SIGINT|SIGTERM)[ while <stage>]: <what stopped>`` line and exit 130; what the command
writes appears whole or not at all (``outputs.atomic_dir``), so the line can say so.

Two forms of the same guard::

    @guarded_cli("protocol stopped, nothing written")
    def cli(argv=None) -> int: ...

    with CliGuard("stopped; no report or weights written") as cmd:
        cmd.stage = "loading the sources"     # named in the interrupted line
        ...
        return 0
    return cmd.exit_code
"""
from __future__ import annotations

import functools
import signal
import sys
from collections.abc import Callable
from types import TracebackType
from typing import Any, ParamSpec

from drivirl_nodes.core.errors import DrivirlError

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130            # 128 + SIGINT, as a shell reports a Ctrl-C'd process

_Args = ParamSpec("_Args")


class CliGuard:
    """A command's body: a ``DrivirlError`` -> one ``error:`` line, ``exit_code`` 2; a
    ``KeyboardInterrupt`` -> one interrupted line, ``exit_code`` 130 (both suppressed, so the
    statement after the ``with`` returns ``exit_code``). ``stopped`` says what the stop left
    (a callable is asked when the stop comes, e.g. for a count); ``stage`` is what the command
    was doing. ``sigterm``: SIGTERM stops the command like Ctrl-C while the guard is on (the
    previous handler is restored after it)."""

    def __init__(self, stopped: str | Callable[[], str], *, sigterm: bool = True,
                 newline: bool = True) -> None:
        self.stopped = stopped
        self.stage = ""
        self.exit_code = 0
        self._sigterm = sigterm
        self._previous: Any = None
        self.signal_name = "SIGINT"      # a KeyboardInterrupt is Ctrl-C unless SIGTERM came
        self._newline = newline     # end a progress bar's line first

    def interrupted_line(self) -> str:
        what = self.stopped() if callable(self.stopped) else self.stopped
        where = f" while {self.stage}" if self.stage else ""
        first = "\n" if self._newline else ""
        return f"{first}[drivirl] interrupted ({self.signal_name}){where}: {what}"

    def __enter__(self) -> CliGuard:
        if self._sigterm:
            self._previous = signal.signal(signal.SIGTERM, self._on_sigterm)
        return self

    def _on_sigterm(self, signum: int, frame: Any) -> None:
        self.signal_name = "SIGTERM"
        raise KeyboardInterrupt

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> bool:
        if self._sigterm:
            signal.signal(signal.SIGTERM, self._previous)
        if kind is not None and issubclass(kind, DrivirlError):
            print(f"error: {exc}", file=sys.stderr, flush=True)
            self.exit_code = EXIT_BAD_INPUT
            return True
        if kind is not None and issubclass(kind, KeyboardInterrupt):
            print(self.interrupted_line(), file=sys.stderr, flush=True)
            self.exit_code = EXIT_INTERRUPTED
            return True
        return False


def guarded_cli(stopped: str | Callable[[], str], *, sigterm: bool = True
                ) -> Callable[[Callable[_Args, int]], Callable[_Args, int]]:
    """A command entry point run inside a :class:`CliGuard` (its return value, else 2 / 130)."""
    def wrap(main: Callable[_Args, int]) -> Callable[_Args, int]:
        @functools.wraps(main)
        def run(*args: _Args.args, **kwargs: _Args.kwargs) -> int:
            with CliGuard(stopped, sigterm=sigterm) as cmd:
                return main(*args, **kwargs)
            return cmd.exit_code
        return run
    return wrap
