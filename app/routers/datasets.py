"""Datasets: one-shot uploads (the body is the file), listing, deletion."""

from __future__ import annotations

import json
import logging
import time
from functools import partial
from typing import Annotated

from fastapi import APIRouter, Header, HTTPException, Query, Request
from fastapi.concurrency import run_in_threadpool
from sqlalchemy import select
from starlette.requests import ClientDisconnect

from ..autodiag import on_dataset_deleted, on_upload
from ..deps import CurrentKey, RowId, DbDep, ReadSession, SettingsDep, get_project, require
from ..idempotency import IdempotencyKey, fingerprint, remember, replay
from ..ingest import DatasetError, DigestMismatch, dataset_out, ingest, release_blob
from ..metrics import UPLOAD_BYTES
from ..models import Dataset, Project
from ..responses import JSONResponse
from ..storage import BlobStore, BodyTooLarge
from ..workers import live_kinds
from .common import (TASK_INDEX, check_identity, check_name, check_source, dataset_error, expected_sha256, media_type,
                     whole_number)

router = APIRouter(tags=["datasets"])
log = logging.getLogger("e4p.upload")

UPLOAD_BODY = {"requestBody": {"required": True, "description": "the dataset file itself: Parquet, a zip/tar of a "
               "LeRobot dataset folder, or a zipped zarr replay buffer",
               "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}}}


FORM_DATA = "application/x-www-form-urlencoded"
FORM_DATA_HINT = ("; the body came as form data without one newline byte: curl -d @FILE drops a file's newline "
                  "bytes, so send it unchanged with curl --data-binary @FILE (or e4p upload PROJECT FILE)")


def _no_newline(path) -> bool:
    """Whether the file holds no CR or LF byte at all, as a binary file curl -d sent; any real
    Parquet file or archive has them within its first kilobytes, so the read stops there."""
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            if b"\n" in block or b"\r" in block:
                return False
    return True


def _check_not_multipart(content_type: str | None) -> None:
    """A multipart body (curl -F) wraps the file in boundaries: not the file, so say how to send it.
    A form-data Content-Type is no such sign: curl --data-binary @FILE, the way to send a file
    unchanged, labels it form data too, just as curl -d @FILE (which strips its newlines) does."""
    if media_type(content_type) == "multipart/form-data":
        raise HTTPException(415, "the body is a multipart form (curl -F); send the file itself as the body: "
                                 "curl --data-binary @FILE (or e4p upload PROJECT FILE)")


def _dataset_gone(s, answer: dict) -> bool:
    """Whether the dataset a recorded upload answer describes was deleted since (its id and digest: a
    database made before migration 0005 may have given a deleted dataset's id to a later one)."""
    ds = s.get(Dataset, answer["id"])
    return ds is None or ds.sha256 != answer["sha256"]


@router.post("/projects/{project}/datasets", status_code=201, openapi_extra=UPLOAD_BODY,
             responses={200: {"description": "the same bytes were already uploaded: the existing dataset"}})
async def upload_dataset(project: str, request: Request, key: CurrentKey, db: DbDep, settings: SettingsDep,
                         source: Annotated[str | None, Query()] = None, name: Annotated[str | None, Query()] = None,
                         task_index: Annotated[int | None, Query(ge=0, le=2**31 - 1, description=TASK_INDEX)] = None,
                         content_digest: Annotated[str | None, Header()] = None,
                         idempotency_key: IdempotencyKey = None,
                         content_length: Annotated[str | None, Header()] = None,
                         content_type: Annotated[str | None, Header(include_in_schema=False)] = None,
                         content_encoding: Annotated[str | None, Header(include_in_schema=False)] = None):
    """Upload one dataset file as the request body; 201 once stored and validated."""
    require(key, "upload", project)
    _check_not_multipart(content_type)
    check_identity(content_encoding)
    with db.read() as s:
        proj = get_project(s, project)
    source = check_source(source)
    name = check_name(name)
    want = expected_sha256(content_digest)
    route = f"POST /projects/{project}/datasets?source={source}&name={name}&task_index={task_index}"
    # the body is not read yet: its length (and digest, where sent) tell a retry from another file
    asked = fingerprint(content_length, want)
    if (replayed := replay(db, key.key_id, idempotency_key, route, gone=_dataset_gone, request=asked)) is not None:
        return replayed
    limit = settings.max_upload_bytes
    if whole_number(content_length) and int(content_length) > limit:
        raise HTTPException(413, f"body of {content_length} bytes is over the upload limit of {limit} bytes "
                                 "(E4P_MAX_UPLOAD_BYTES)")
    store = BlobStore(settings)
    t0 = time.perf_counter()
    try:
        got = await store.receive(request.stream(), limit)
    except BodyTooLarge:
        raise HTTPException(413, f"body is over the upload limit of {limit} bytes (E4P_MAX_UPLOAD_BYTES)") from None
    except ClientDisconnect:
        raise HTTPException(400, "the client disconnected before the body was complete; nothing was kept") from None
    UPLOAD_BYTES.inc(got.size)
    if got.size == 0:
        got.digest.cancel()
        got.path.unlink(missing_ok=True)
        raise HTTPException(422, "the request body is empty: send the dataset file itself as the body")
    t1 = time.perf_counter()
    # curl -d's mark: not one newline byte in the whole file (looked for before ingest consumes it)
    stripped = media_type(content_type) == FORM_DATA and await run_in_threadpool(_no_newline, got.path)
    try:
        res = await run_in_threadpool(ingest, db, settings, proj, source, name, got.path, got.digest, got.size,
                                      key.key_id, expected_sha256=want,
                                      on_created=on_upload(db, settings.lease_seconds), task_index=task_index)
    except DigestMismatch as e:
        raise HTTPException(400, e.message) from None
    except DatasetError as e:
        err = dataset_error(e)
        if stripped and err.status_code == 422:
            err.detail["msg"] += FORM_DATA_HINT
        raise err from None
    log.info(json.dumps({"event": "dataset_upload", "project": project, "dataset": res.dataset.id,
                         "created": res.created, "bytes": got.size, "receive_s": round(t1 - t0, 3),
                         "ingest_s": round(time.perf_counter() - t1, 3)}))
    body = dataset_out(res.dataset, project)
    status = 201 if res.created else 200
    remember(db, key.key_id, idempotency_key, route, status, body, request=asked)
    return JSONResponse(body, status_code=status)


@router.get("/projects/{project}/datasets")
def list_datasets(project: str, key: CurrentKey, session: ReadSession,
                  source: Annotated[str | None, Query()] = None) -> list[dict]:
    """The project's datasets in upload order, of one source where `source` is given."""
    require(key, "read", project)
    proj = get_project(session, project)
    q = select(Dataset).where(Dataset.project_id == proj.id).order_by(Dataset.id)
    if source is not None:
        q = q.where(Dataset.source == check_source(source))
    return [dataset_out(d, project) for d in session.scalars(q)]


def _dataset_and_project(session, dataset_id: int) -> tuple[Dataset, Project]:
    ds = session.get(Dataset, dataset_id)
    if ds is None:
        raise HTTPException(404, f"no dataset with id {dataset_id}")
    return ds, session.get(Project, ds.project_id)


@router.get("/datasets/{dataset_id}")
def read_dataset(dataset_id: RowId, key: CurrentKey, session: ReadSession) -> dict:
    """One dataset: episodes, frames, features, tasks, per-dimension statistics and notes."""
    ds, proj = _dataset_and_project(session, dataset_id)
    require(key, "read", proj.name)
    return dataset_out(ds, proj.name)


@router.delete("/datasets/{dataset_id}", status_code=204)
def delete_dataset(dataset_id: RowId, key: CurrentKey, db: DbDep, settings: SettingsDep) -> None:
    """Delete a dataset (admin); its blob goes when no other dataset holds the same bytes. The current
    boundaries computed from it turn stale (and are diagnosed again with auto_diagnose)."""
    with db.read() as s:
        _, proj = _dataset_and_project(s, dataset_id)
    require(key, "admin", proj.name)
    with db.write() as s:
        ds = s.get(Dataset, dataset_id)
        if ds is None:
            raise HTTPException(404, f"no dataset with id {dataset_id}")
        sha = ds.sha256
        s.delete(ds)
        s.flush()
        on_dataset_deleted(s, s.get(Project, ds.project_id), dataset_id,
                           partial(live_kinds, s, db, settings.lease_seconds))
    release_blob(db, settings, sha)
