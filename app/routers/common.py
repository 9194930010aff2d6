"""Helpers the upload routes share: names, digests, errors."""

from __future__ import annotations

import base64
import binascii
import re
import unicodedata

from fastapi import HTTPException

from ..models import SOURCES

_DIGEST = re.compile(r"^\s*sha-256\s*=\s*:([A-Za-z0-9+/=]+):\s*$", re.I)


def media_type(content_type: str | None) -> str:
    """A Content-Type header's media type, lower case, without its parameters ("; charset=…")."""
    return (content_type or "").split(";")[0].strip().lower()


def check_identity(content_encoding: str | None) -> None:
    """Refuse a compressed body (Content-Encoding: gzip, as a station's HTTP library may send to save
    bandwidth): stored as it came, it read as "not a Parquet file, zip or tar archive". RFC 9110
    answers a content coding the server does not take with a 415 naming what it takes."""
    codings = [c.strip().lower() for c in (content_encoding or "").split(",") if c.strip()]
    if any(c != "identity" for c in codings):
        raise HTTPException(415, f"Content-Encoding {content_encoding!r} is not taken: send the file's own bytes, "
                                 "without a Content-Encoding (a .tar.gz archive goes up as it is; "
                                 "Parquet and zarr compress inside the file)", headers={"Accept-Encoding": "identity"})


def check_source(source: str | None) -> str:
    if source not in SOURCES:
        raise HTTPException(422, f"source must be one of pt, pm, tm (got {source!r}): pt = precise target-task "
                                 "teleop, pm = precision-mismatched same task, tm = precise other task")
    return source


TASK_INDEX = ("the task these demos show: given to a file without a task_index column (a UMI zarr, a bare "
              "Parquet) in a project whose datasets have one, or renumbering a file's tasks from it, its lowest "
              "becoming this one (LeRobot numbers every dataset's tasks from 0); pt and pm files without the "
              "column default to the one task of the project's pt datasets")


def whole_number(value: str | None) -> bool:
    """Whether a header or metadata value is a plain decimal number (str.isdigit alone
    also takes '²' and other digits int() refuses)."""
    return value is not None and value.isascii() and value.isdigit()


def check_task_index(value: str | None) -> int | None:
    """A task index given as text (tus metadata)."""
    if value is None or value == "":
        return None
    if not whole_number(value) or int(value) > 2**31 - 1:
        raise HTTPException(422, f"task_index must be a whole number from 0 (got {value!r})")
    return int(value)


def check_name(name: str | None, what: str = "name") -> str | None:
    if name is None:
        return None
    if not name.strip() or len(name) > 300:
        raise HTTPException(422, f"{what} must be 1 to 300 characters")
    # U+FFFD is what undecodable bytes turn into: the sender's text was not UTF-8
    if "\ufffd" in name or any(unicodedata.category(c) in ("Cc", "Cs") for c in name):
        raise HTTPException(422, f"{what} must be UTF-8 text without control characters")
    return name


def expected_sha256(content_digest: str | None) -> str | None:
    """The hex SHA-256 a `Content-Digest: sha-256=:<base64>:` header promises."""
    if content_digest is None:
        return None
    for part in content_digest.split(","):
        m = _DIGEST.match(part)
        if m:
            try:
                raw = base64.b64decode(m.group(1), validate=True)
            except binascii.Error:
                break
            if len(raw) == 32:
                return raw.hex()
            break
    raise HTTPException(400, "Content-Digest must be 'sha-256=:<base64 of the 32-byte digest>:'")


def dataset_error(e, *, tus: bool = False) -> HTTPException:
    """A refused dataset's answer: 422, or its own status (409 OtherSource, RepeatedEpisodes, …).
    To a tus PATCH a 409 says the offset was wrong, and a client asks the offset and sends again:
    the refusal is a 422 there, as it is once the upload has failed."""
    status = getattr(e, "status", 422)
    return HTTPException(422 if tus and status == 409 else status, e.to_dict())
