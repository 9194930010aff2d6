"""The one error a dataset reader raises: it names the file, column and row at fault."""

from __future__ import annotations

import errno


class DatasetError(ValueError):
    def __init__(self, message: str, *, file: str | None = None, column: str | None = None,
                 row: int | None = None):
        self.message, self.file, self.column, self.row = message, file, column, row
        where = ", ".join(f"{k} {v!r}" if k != "row" else f"row {v}"
                          for k, v in (("file", file), ("column", column), ("row", row)) if v is not None)
        super().__init__(f"{message} ({where})" if where else message)

    def to_dict(self) -> dict:
        return {"msg": str(self), "file": self.file, "column": self.column, "row": self.row}


class Stopped(Exception):
    """A scan its caller stopped (`scan(stop=…)`): the answer was no longer wanted."""


def disk_full(e: BaseException) -> bool:
    """This machine's disk (or quota) filling: its trouble, not a corrupt upload's."""
    return isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT)
