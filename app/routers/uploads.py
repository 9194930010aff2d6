"""Resumable uploads by the tus 1.0 protocol: core, creation, checksum, termination, expiration.

The bytes of an open upload live in `uploads/<id>.part`; the file's size *is*
the upload's offset, so an upload survives a server restart and resumes where
the last fsynced PATCH left it. When the last byte arrives the file goes
through the same validation as a one-shot upload and becomes a dataset. An open
upload that receives nothing for `E4P_UPLOAD_EXPIRY_HOURS` expires: its row and
part file are removed (by the API's periodic sweep, or when it is next asked for).
"""

from __future__ import annotations

import base64
import binascii
import fcntl
import hashlib
import json
import logging
import os
import time
import uuid
from datetime import datetime, timedelta, timezone
from email.utils import format_datetime
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Header, HTTPException, Request, Response
from fastapi.concurrency import run_in_threadpool
from sqlalchemy import delete, select
from starlette.requests import ClientDisconnect

from e4p.hashing import CHUNK_CHECKSUMS

from ..autodiag import on_upload
from ..deps import CurrentKey, DbDep, SettingsDep, get_project, require
from ..ingest import DatasetError, dataset_out, ingest
from ..metrics import UPLOAD_BYTES
from ..models import Dataset, Project, Upload, utcnow
from ..storage import BodyTooLarge, FollowedDigests, Hashing, upload_part, write_stream
from .common import check_identity, check_name, check_source, check_task_index, dataset_error, whole_number

router = APIRouter(prefix="/uploads", tags=["uploads (tus)"])

log = logging.getLogger("e4p.upload")
# the SHA-256 of each open upload this process has taken the chunks of, so far
FOLLOWED = FollowedDigests()

TUS_VERSION = "1.0.0"
EXTENSIONS = "creation,checksum,termination,expiration"
# e4p.client takes the first of these a server lists that it has too: CRC32C where both have it
CHECKSUMS = {**CHUNK_CHECKSUMS, "sha256": hashlib.sha256, "md5": hashlib.md5}


def _tus_headers(**extra) -> dict:
    """tus headers by their names with '_' for '-'. Tus-Resumable, on every answer but OPTIONS's,
    is TusResumableOnEveryAnswer's to add."""
    return {k.replace("_", "-"): str(v) for k, v in extra.items()}


class TusResumableOnEveryAnswer:
    """tus 1.0: every answer but OPTIONS's carries Tus-Resumable, errors included. The routes put it
    on their own; a refused key (401), a refused body (415, 422), a full disk (507) came from code
    that knows nothing of tus, without it."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] == "OPTIONS" or not scope["path"].startswith("/api/v1/uploads"):
            return await self.app(scope, receive, send)

        async def tagged(message):
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                if not any(k.lower() == b"tus-resumable" for k, _ in headers):
                    message = {**message, "headers": headers + [(b"tus-resumable", TUS_VERSION.encode())]}
            await send(message)

        await self.app(scope, receive, tagged)


def _check_resumable(value: str | None) -> None:
    if value != TUS_VERSION:
        raise HTTPException(412, f"Tus-Resumable must be {TUS_VERSION}", headers=_tus_headers(Tus_Version=TUS_VERSION))


def _metadata(header: str | None) -> dict[str, str]:
    out: dict[str, str] = {}
    for pair in filter(None, (p.strip() for p in (header or "").split(","))):
        k, _, v = pair.partition(" ")
        try:
            out[k] = base64.b64decode(v.strip(), validate=True).decode("utf-8") if v else ""
        except (binascii.Error, UnicodeDecodeError):
            raise HTTPException(422, f"Upload-Metadata value for {k!r} is not base64 of UTF-8 text") from None
    return out


def _finishing(settings, upload_id: str) -> Path:
    """Where a complete upload's bytes are while they are validated (tmp/, emptied at start)."""
    return settings.tmp_dir / f"tus-{upload_id}.part"


# The uploads this server is finishing (validating, storing, recording), from the moment their part
# leaves uploads/ until their row says finished or failed. The file in tmp/ did not mark it to the end:
# ingest consumes it before the row is written, and in that gap the sweep took the upload for one whose
# bytes were lost and expired it by its creation time (the dataset stored, its upload gone: the client's
# GET after the 204 was a 404), and GET said "open" at offset 0 (a client that lost the answer sent it all
# again). One server to a data folder (`e4p serve` holds it), so this process's word, with the file, is
# the whole truth.
_FINISHING: set[str] = set()


def _being_finished(settings, upload_id: str) -> bool:
    """Whether the upload's bytes are all in and being validated and recorded."""
    return upload_id in _FINISHING or _finishing(settings, upload_id).exists()


def _offset(settings, up: Upload) -> int:
    """The upload's offset: the size of its part file (what was fsynced), or all of it once
    complete. With neither file (a crash while it was validated) it starts again from 0."""
    part = upload_part(settings, up.id)
    if up.status == "finished" or _being_finished(settings, up.id):
        return up.length
    return part.stat().st_size if part.exists() else 0


def _load(db, upload_id: str) -> tuple[Upload, Project]:
    with db.read() as s:
        up = s.get(Upload, upload_id)
        if up is None:
            raise HTTPException(404, f"no upload {upload_id!r} (never created, terminated, or expired)")
        return up, s.get(Project, up.project_id)


def _expires_at(settings, up: Upload) -> datetime | None:
    """When an open upload expires: its expiry period after bytes last arrived (the part
    file's mtime: every PATCH writes it), or after its creation when it has none yet."""
    if up.status != "open":
        return None
    try:
        last = datetime.fromtimestamp(upload_part(settings, up.id).stat().st_mtime, timezone.utc).replace(tzinfo=None)
    except FileNotFoundError:
        last = up.created_at
    return last + timedelta(hours=settings.upload_expiry_hours)


def _expired(settings, up: Upload) -> bool:
    at = _expires_at(settings, up)
    return at is not None and at <= utcnow() and not _being_finished(settings, up.id)


def _http_date(at: datetime) -> str:
    return format_datetime(at.replace(tzinfo=timezone.utc), usegmt=True)


def expire(db, settings, up: Upload) -> bool:
    """Remove an expired open upload, its row and its part file; False if it is not expired
    after all, or a PATCH to it is running (it holds the part's lock)."""
    part = upload_part(settings, up.id)
    try:
        fd = os.open(part, os.O_RDONLY)
    except FileNotFoundError:
        fd = None
    try:
        if fd is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                return False
        if not _expired(settings, up):  # again, under the lock: bytes may have arrived since it was read
            return False
        with db.write() as s:
            gone = s.execute(delete(Upload).where(Upload.id == up.id, Upload.status == "open")).rowcount == 1
        if gone:
            part.unlink(missing_ok=True)
        return gone
    finally:
        if fd is not None:
            os.close(fd)


def expire_uploads(db, settings) -> int:
    """The periodic sweep: remove every expired open upload. Returns how many."""
    with db.read() as s:
        open_uploads = s.scalars(select(Upload).where(Upload.status == "open")).all()
    return sum(expire(db, settings, up) for up in open_uploads if _expired(settings, up))


def _load_open(db, settings, upload_id: str, key) -> tuple[Upload, Project]:
    """`_load` for a key that may upload to its project; an upload found expired is removed
    and answered 410."""
    up, proj = _load(db, upload_id)
    require(key, "upload", proj.name)
    if _expired(settings, up) and expire(db, settings, up):
        raise HTTPException(410, f"upload {upload_id} expired: no bytes arrived for {settings.upload_expiry_hours:g} "
                                 "hours (E4P_UPLOAD_EXPIRY_HOURS), so it was removed; start a new upload")
    return up, proj


@router.options("", status_code=204)
def tus_options(settings: SettingsDep) -> Response:
    """tus discovery: the version, the extensions, the largest upload and the checksum algorithms taken."""
    return Response(status_code=204, headers=_tus_headers(Tus_Resumable=TUS_VERSION, Tus_Version=TUS_VERSION,
                                                          Tus_Extension=EXTENSIONS,
                                                          Tus_Max_Size=settings.max_upload_bytes,
                                                          Tus_Checksum_Algorithm=",".join(CHECKSUMS)))


@router.post("", status_code=201)
def create_upload(request: Request, key: CurrentKey, db: DbDep, settings: SettingsDep,
                  tus_resumable: Annotated[str | None, Header()] = None,
                  upload_length: Annotated[str | None, Header()] = None,
                  upload_metadata: Annotated[str | None, Header()] = None,
                  upload_concat: Annotated[str | None, Header()] = None) -> Response:
    """Create an upload; metadata `project`, `source`, `name`, `filename`, optional `task_index`."""
    _check_resumable(tus_resumable)
    if upload_concat is not None:
        # tus-js-client's parallelUploads sends parts as `partial` uploads without asking the server's
        # extensions: each part would be validated as a whole dataset file and refused as a broken one
        raise HTTPException(400, "Upload-Concat: this server does not take the concatenation extension "
                                 "(Tus-Extension does not list it); send the file as one upload "
                                 "(tus-js-client: parallelUploads 1)")
    meta = _metadata(upload_metadata)
    project = meta.get("project")
    if not project:
        raise HTTPException(422, "Upload-Metadata must name the project (key 'project')")
    require(key, "upload", project)
    source = check_source(meta.get("source"))
    name = check_name(meta.get("name"))
    filename = check_name(meta.get("filename"), "filename") or "upload"
    task_index = check_task_index(meta.get("task_index"))
    if not whole_number(upload_length):
        raise HTTPException(400, "Upload-Length must be the total size in bytes (deferred length is not supported)")
    length = int(upload_length)
    if length == 0:
        raise HTTPException(422, "Upload-Length is 0: an empty file is not a dataset")
    if length > settings.max_upload_bytes:
        raise HTTPException(413, f"Upload-Length {length} is over the limit of {settings.max_upload_bytes} bytes")
    with db.write() as s:
        proj = get_project(s, project)
        up = Upload(id=uuid.uuid4().hex, project_id=proj.id, source=source, name=name or filename,
                    filename=filename, task_index=task_index, length=length, created_by=key.key_id)
        s.add(up)
    upload_part(settings, up.id).touch()
    # a path, which the client resolves against the address it used (RFC 3986; tuspy, tus-js-client
    # and e4p.client do): an absolute URL from the request said http:// behind a TLS proxy whose
    # forwarded headers uvicorn does not trust, and the client sent its key there in the clear
    location = request.url_for("head_upload", upload_id=up.id).path
    return Response(status_code=201, headers=_tus_headers(Location=location, Upload_Offset=0,
                                                          Upload_Expires=_http_date(_expires_at(settings, up))))


@router.head("/{upload_id}", name="head_upload")
def head_upload(upload_id: str, key: CurrentKey, db: DbDep, settings: SettingsDep) -> Response:
    """tus: how many bytes the server holds (Upload-Offset), where a client resumes, and when it expires."""
    up, proj = _load_open(db, settings, upload_id, key)
    expires = _expires_at(settings, up)
    return Response(status_code=200, headers=_tus_headers(
        Upload_Offset=_offset(settings, up), Upload_Length=up.length, Cache_Control="no-store",
        **({"Upload_Expires": _http_date(expires)} if expires else {})))


@router.get("/{upload_id}")
def read_upload(upload_id: str, key: CurrentKey, db: DbDep, settings: SettingsDep) -> dict:
    """The upload's state as JSON (not part of tus): offset, status, the dataset it became (its
    description, as a one-shot upload's answer gives it: a station's key may lack `read`)."""
    up, proj = _load_open(db, settings, upload_id, key)
    expires = _expires_at(settings, up)
    dataset = None
    if up.dataset_id is not None:
        with db.read() as s:
            ds = s.get(Dataset, up.dataset_id)
            dataset = dataset_out(ds, proj.name) if ds is not None else None
    return {"id": up.id, "project": proj.name, "source": up.source, "name": up.name, "filename": up.filename,
            "task_index": up.task_index, "length": up.length, "offset": _offset(settings, up),
            "status": "validating" if up.status == "open" and _being_finished(settings, up.id) else up.status,
            "dataset_id": up.dataset_id, "dataset": dataset,
            "expires_at": expires.isoformat() + "Z" if expires else None, "error": up.error}


def _parse_checksum(header: str | None):
    if header is None:
        return None
    algo, _, value = header.strip().partition(" ")
    if algo not in CHECKSUMS:
        raise HTTPException(400, f"Upload-Checksum algorithm {algo!r} is not supported; use one of {list(CHECKSUMS)}")
    try:
        return CHECKSUMS[algo](), base64.b64decode(value, validate=True)
    except binascii.Error:
        raise HTTPException(400, "Upload-Checksum value must be base64") from None


@router.patch("/{upload_id}", status_code=204, openapi_extra={"requestBody": {"content": {
    "application/offset+octet-stream": {"schema": {"type": "string", "format": "binary"}}}}})
async def patch_upload(upload_id: str, request: Request, key: CurrentKey, db: DbDep, settings: SettingsDep,
                       tus_resumable: Annotated[str | None, Header()] = None,
                       upload_offset: Annotated[str | None, Header()] = None,
                       upload_checksum: Annotated[str | None, Header()] = None,
                       content_type: Annotated[str | None, Header()] = None,
                       content_encoding: Annotated[str | None, Header(include_in_schema=False)] = None) -> Response:
    """tus: the next bytes from Upload-Offset, checked against Upload-Checksum where sent; the last of them
    is answered once the file is validated and recorded as a dataset (422 naming what is wrong if not)."""
    _check_resumable(tus_resumable)
    up, proj = _load_open(db, settings, upload_id, key)
    if content_type != "application/offset+octet-stream":
        raise HTTPException(415, "PATCH body must have Content-Type application/offset+octet-stream")
    check_identity(content_encoding)  # a gzipped chunk's bytes are not the file's: its offsets would be wrong
    if up.status == "failed":
        # what its validation said, again: a client that lost that answer (HEAD says offset 0) learns it here
        raise HTTPException(422, up.error or f"upload {upload_id} failed validation")
    if up.status != "open":
        raise HTTPException(409, f"upload {upload_id} is already {up.status}")
    if not whole_number(upload_offset):
        raise HTTPException(400, "Upload-Offset header must be the byte offset this chunk starts at")
    if _being_finished(settings, upload_id):
        raise HTTPException(409, f"upload {upload_id} is complete and being validated; GET /api/v1/uploads/"
                                 f"{upload_id} for its status", headers=_tus_headers(Upload_Offset=up.length))
    checksum = _parse_checksum(upload_checksum)
    part = upload_part(settings, upload_id)
    # created if missing: a crash while the last chunk was validated leaves the upload open and its
    # bytes gone (they had moved to tmp/, which the next start empties); HEAD says 0, resume from there
    with os.fdopen(os.open(part, os.O_RDWR | os.O_CREAT, 0o600), "r+b") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise HTTPException(423, "another PATCH to this upload is in progress") from None
        with db.read() as s:
            if s.get(Upload, upload_id) is None:  # expired (or terminated) since it was loaded
                os.unlink(part)  # the part this PATCH's open created again
                raise HTTPException(404, f"no upload {upload_id!r} (expired or terminated)")
        start = os.fstat(f.fileno()).st_size
        if int(upload_offset) != start:
            raise HTTPException(409, f"Upload-Offset {upload_offset} does not match the server's offset {start}; "
                                     "HEAD the upload and resume from there", headers=_tus_headers(Upload_Offset=start))
        f.seek(start)
        complete_chunk = True
        followed = FOLLOWED.extend(upload_id, f.fileno())

        def drop_chunk() -> None:
            f.truncate(start)
            FOLLOWED.restore(upload_id, f.fileno())  # the file as its digest was kept, bar its mtime

        try:
            hashes = ((checksum[0],) if checksum else ()) + ((followed,) if followed is not None else ())
            await write_stream(f, request.stream(), up.length - start, hashes)
        except BodyTooLarge:
            drop_chunk()
            raise HTTPException(413, f"chunk runs past the declared Upload-Length {up.length}") from None
        except ClientDisconnect:
            complete_chunk = False  # what reached the file stays (all but the last batch): offset = its size
        except OSError:
            drop_chunk()  # the disk full (507): the chunk goes whole, and the space it had taken with it
            raise
        f.flush()
        if checksum and (not complete_chunk or checksum[0].digest() != checksum[1]):
            drop_chunk()  # an unverifiable or corrupt chunk is dropped whole
            if complete_chunk:
                raise HTTPException(460, "Upload-Checksum does not match the chunk; it was discarded, resend it",
                                    headers=_tus_headers(Upload_Offset=start))
            return Response(status_code=204, headers=_tus_headers(Upload_Offset=start))
        await run_in_threadpool(os.fsync, f.fileno())
        offset = os.fstat(f.fileno()).st_size
        UPLOAD_BYTES.inc(offset - start)
        if followed is not None and complete_chunk:
            FOLLOWED.keep(upload_id, f.fileno(), followed)
        else:  # none kept, or cut off: what reached the file is not known to be what the digest took in
            FOLLOWED.drop(upload_id)
    if offset < up.length:
        return Response(status_code=204, headers=_tus_headers(Upload_Offset=offset,
                                                              Upload_Expires=_http_date(_expires_at(settings, up))))
    return await _finish(up, proj, part, db, settings, key.key_id)


async def _finish(up: Upload, proj: Project, part: Path, db, settings, key_id) -> Response:
    # move out of uploads/ first: ingest consumes its temp file whatever the outcome
    temp = _finishing(settings, up.id)
    _FINISHING.add(up.id)
    try:
        followed = FOLLOWED.take(up.id, part)
        os.replace(part, temp)
        # the SHA-256 that followed the chunks; else computed beside the validating read, not before it
        digest = Hashing(temp, known=followed)
        t0 = time.perf_counter()
        try:
            res = await run_in_threadpool(ingest, db, settings, proj, up.source, up.name, temp, digest,
                                          up.length, key_id, on_created=on_upload(db, settings.lease_seconds),
                                          label=up.filename, task_index=up.task_index)
        except DatasetError as e:
            with db.write() as s:
                if (row := s.get(Upload, up.id)) is not None:  # gone with its project, if that was deleted
                    row.status, row.error = "failed", e.to_dict()
            raise dataset_error(e, tus=True) from None
        with db.write() as s:
            if (row := s.get(Upload, up.id)) is not None:
                row.status, row.dataset_id = "finished", res.dataset.id
        log.info(json.dumps({"event": "dataset_upload", "via": "tus", "upload": up.id, "project": proj.name,
                             "dataset": res.dataset.id, "created": res.created, "bytes": up.length,
                             "ingest_s": round(time.perf_counter() - t0, 3),
                             "sha256": "followed the chunks" if followed else "read back"}))
        return Response(status_code=204, headers=_tus_headers(Upload_Offset=up.length, E4P_Dataset_Id=res.dataset.id))
    finally:
        _FINISHING.discard(up.id)  # the row says what became of it by now


@router.delete("/{upload_id}", status_code=204)
def terminate_upload(upload_id: str, key: CurrentKey, db: DbDep, settings: SettingsDep,
                     tus_resumable: Annotated[str | None, Header()] = None) -> Response:
    """tus termination: abandon an open upload, removing its bytes."""
    _check_resumable(tus_resumable)
    up, proj = _load(db, upload_id)
    require(key, "upload", proj.name)
    with db.write() as s:
        row = s.get(Upload, upload_id)
        if row is not None:
            s.delete(row)
    upload_part(settings, upload_id).unlink(missing_ok=True)
    FOLLOWED.drop(upload_id)
    return Response(status_code=204)
