"""Errors raised by the core, each naming where the problem is."""
from __future__ import annotations


class DrivirlError(Exception):
    """Base class of every error drivirl raises on purpose."""


class DataError(DrivirlError):
    """Bad input data: names the file and, where known, the line and the column/field."""

    def __init__(self, message: str, *, path: str | None = None, line: int | None = None,
                 column: str | None = None) -> None:
        self.path, self.line, self.column, self.reason = path, line, column, message
        where = []
        if path is not None:
            where.append(str(path))
        if line is not None:
            where.append(f"line {line}")
        if column is not None:
            where.append(f"column {column}")
        super().__init__((": ".join([", ".join(where), message])) if where else message)


class ConfigError(DrivirlError):
    """Bad configuration or weights file: names the file and the field."""

    def __init__(self, message: str, *, path: str | None = None, field: str | None = None) -> None:
        self.path, self.field, self.reason = path, field, message
        where = ", ".join(p for p in (str(path) if path else None,
                                       f"field {field!r}" if field else None) if p)
        super().__init__(f"{where}: {message}" if where else message)
