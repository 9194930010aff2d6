"""A Python client for the e4p service, for stations and researchers.

    from e4p.client import Client
    c = Client("http://127.0.0.1:8000", api_key)
    ds = c.upload("umi.zarr.zip", project="atx", source="pm")      # resumable, digest-checked
    job = c.wait(c.diagnose("atx", "pm"))                           # polls with backoff
    print(c.boundaries("atx")["t_pm"]["value"])

Requests that fail to connect, or get a 5xx, are retried with exponential
backoff; a 4xx never is, and raises `E4PError` carrying the server's message.
POSTs carry an Idempotency-Key, so a retry after a lost answer never queues a
job or creates a dataset twice. (This module is the one part of `e4p` that
speaks HTTP; the method code never imports it.)
"""

from __future__ import annotations

import base64
import errno
import hashlib
import json
import logging
import os
import re
import shutil
import ssl
import sys
import tempfile
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor, wait
from pathlib import Path
from typing import Any, Callable, Iterator
from urllib.parse import urljoin, urlsplit

try:
    import fcntl
except ImportError:  # Windows: no lock on the resume state (one upload at a time there)
    fcntl = None

import httpx
from httpx import USE_CLIENT_DEFAULT

from .data.archive import never_read
from .data.lerobot import not_a_dataset
from .data.writers import zip_folder
from .hashing import CHUNK_CHECKSUMS, sha256_file

API = "/api/v1"
TERMINAL = ("succeeded", "failed", "cancelled")
# a job queued this long makes `wait` ask the server whether any worker is alive to run it
ASK_FOR_WORKERS_AFTER_S = 10.0
# how long `wait` rides out a server that stops answering (a restart, an upgrade, the network)
# once it has seen the job: its job runs on in the workers meanwhile
SERVER_AWAY_GIVE_UP_S = 600.0
log = logging.getLogger("e4p.client")
# the station's state (in E4P_STATE_DIR): where each unfinished tus upload is, and its file's digest
RESUME_URLS, DIGESTS = "uploads.json", "digests.json"
# a resumable upload's PATCH size: each PATCH has its own checks and fsync on the server, so fewer
# go faster (1 GiB over loopback: 4.2-4.5 s in 32 MiB chunks, 4.6-5.1 s in 8 MiB ones). A dropped
# connection costs one: the server drops a chunk cut off before its checksum could be checked
CHUNK_BYTES = 32 << 20
MAX_STATE_ENTRIES = 256  # each file's; the oldest go first (uploads that failed and were never resumed)


class E4PError(Exception):
    """The server refused a request (4xx), or kept failing (5xx / no connection)."""

    def __init__(self, status: int | None, detail: Any, method: str = "", path: str = ""):
        self.status, self.detail, self.method, self.path = status, detail, method, path
        super().__init__(f"{status or 'no answer'} from {method} {path}: {_say(detail)}")


def _say(detail: Any) -> str:
    """A refusal's detail as a line: e4p's {"msg", "file", ...} by its message, FastAPI's list of
    validation errors as `field: message` each (not the list's repr, with the body echoed back)."""
    if isinstance(detail, dict):
        return detail.get("msg", json.dumps(detail))
    if isinstance(detail, list) and all(isinstance(e, dict) and "msg" in e for e in detail):
        def one(e: dict) -> str:
            loc = [str(x) for x in e.get("loc", ())]
            where = ".".join(loc[1:] if loc[:1] in (["body"], ["query"], ["path"], ["header"]) and len(loc) > 1
                             else loc)
            msg = str(e["msg"]).removeprefix("Value error, ")
            return f"{where}: {msg}" if where and where != "body" else msg
        return "; ".join(one(e) for e in detail)
    return str(detail)


def _show_progress(wanted: bool | None) -> bool:
    """Progress bars in a terminal (or with E4P_PROGRESS=1), unless asked otherwise."""
    return (os.environ.get("E4P_PROGRESS") == "1" or sys.stderr.isatty()) if wanted is None else wanted


# what an upload's bar says while its last bytes are answered: the server reads every value first
VALIDATING = "the server validates it"
# That answer waits for the server's validating read of the whole file: about 1.5 s a GiB on a fast
# 2-core server, up to 10 on a slow one. So its read timeout is the client's own and a minute more
# for each GiB: a flat 60 s timed a 20 GiB upload out, sent it all again (one-shot) or lost the
# dataset it became (tus).
VALIDATE_S_PER_GIB = 60.0


def _progress_bar(total: int, desc: str, enabled: bool | None):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="B", unit_scale=True, unit_divisor=1024,
                disable=not _show_progress(enabled), file=sys.stderr)


def pack_folder(folder: Path, dest_dir: Path) -> Path:
    """Zip a dataset folder (a LeRobot dataset, a zarr store) with its name as the top entry,
    leaving out what e4p never reads: LeRobot's camera streams (videos/, images/) and hidden
    folders (a Hub clone's .git/, with every file again as an LFS object)."""
    # stored, not deflated: Parquet and zarr chunks are compressed already
    return zip_folder(folder, dest_dir / f"{folder.name}.zip", compress=False, skip=never_read)


def _pieces(chunk: bytes, size: int = 1 << 20) -> Iterator[memoryview]:
    """`chunk` as a PATCH body, in views of `size` bytes. Given whole, httpcore sent it by
    `buffer = buffer[n:]` after each partial socket send, copying the rest every time: a 64 MiB
    chunk cost the client 4.4 CPU-seconds a GiB where 8 MiB ones cost 1.9 (2.2 in views)."""
    view = memoryview(chunk)
    for i in range(0, len(chunk), size):
        yield view[i:i + size]


class _HashBeside:
    """A file's SHA-256 (of its first `size` bytes: those its upload was created with), hashed in a
    thread of its own while the upload goes on."""

    def __init__(self, path: Path, size: int):
        self.path, self.size, self.hashed = path, size, 0
        self._stop = threading.Event()
        pool = ThreadPoolExecutor(1, thread_name_prefix="e4p-upload-hash")
        self._digest = pool.submit(sha256_file, path, self._count, length=size, stop=self._stop)
        pool.shutdown(wait=False)

    def _count(self, n: int) -> None:
        self.hashed += n

    def result(self, progress: bool | None) -> str:
        """The digest, waited for under a bar of its own where it is not done yet."""
        if not self._digest.done():
            with _progress_bar(self.size, f"hash {self.path.name}", progress) as bar:
                while not self._digest.done():
                    bar.update(self.hashed - bar.n)
                    wait([self._digest], timeout=0.1)
                bar.update(self.hashed - bar.n)
        return self._digest.result()

    def hashed_whole(self) -> bool:
        return self._digest.done() and self._digest.exception() is None

    def stop(self) -> None:
        self._stop.set()


def _file_identity(path: Path) -> str:
    """What tells a file from its rewritten self without reading it (the digest kept under it)."""
    st = path.stat()
    return f"{path.resolve()}|{st.st_size}|{st.st_mtime_ns}|{st.st_dev}|{st.st_ino}"


def _tls_refusal(e: Exception, base_url: str) -> str | None:
    """What to do about a TLS handshake that failed, or None where `e` is no TLS failure. It was
    retried six times (16 s) and said "is e4p serve running there?" of a server that was."""
    cause = e
    while cause is not None and not isinstance(cause, ssl.SSLError):
        cause = cause.__cause__ or cause.__context__
    if cause is None:
        return None
    if isinstance(cause, ssl.SSLCertVerificationError):
        return (f"{base_url}'s TLS certificate is not trusted on this machine ({cause.verify_message}): give it "
                "the certificate of the authority that signed it, SSL_CERT_FILE=/path/to/ca.pem")
    if cause.reason in ("WRONG_VERSION_NUMBER", "RECORD_LAYER_FAILURE", "HTTP_REQUEST", "PACKET_LENGTH_TOO_LONG"):
        return f"{base_url} does not answer in TLS ({cause.reason}): is its address http:// rather than https://?"
    return f"the TLS handshake with {base_url} failed: {cause}"


def _server_root(url: str) -> str:
    """The server's root URL from what a person types: http:// added when no scheme is given
    (as curl does), and the API's own /api/v1 taken off (a 404 on every call otherwise)."""
    url = url.strip().rstrip("/")
    if "://" not in url:
        url = "http://" + url
    return url.removesuffix(API).rstrip("/")


class _NoWorkerWatch:
    """Whether a job waits in the queue of a server with no worker alive: asked of /healthz every
    10 s once the job has been queued 10 s (a worker takes a job within a second of its poll)."""

    def __init__(self, client: "Client"):
        self.client = client
        self.queued_since = self.asked = None
        self.none = self.told = False

    def stranded(self, job: dict) -> bool:
        now = time.monotonic()
        if job["status"] != "queued":
            self.queued_since, self.none = None, False
        elif self.queued_since is None:
            self.queued_since = now
        elif now - self.queued_since >= ASK_FOR_WORKERS_AFTER_S and (
                self.asked is None or now - self.asked >= ASK_FOR_WORKERS_AFTER_S):
            self.asked = now
            self.none = self.client.healthz().get("workers") == 0  # an older server does not say: no news
        return self.none

    def tell(self) -> bool:
        """True the first time only."""
        first, self.told = not self.told, True
        return first


class Client:
    def __init__(self, base_url: str, api_key: str, *, timeout: float = 60.0, retries: int = 5,
                 backoff: float = 0.5, state_dir: str | Path | None = None, transport=None):
        self.base_url = _server_root(base_url)
        self.retries, self.backoff = retries, backoff
        self.state_dir = Path(state_dir or os.environ.get("E4P_STATE_DIR") or Path.home() / ".cache" / "e4p")
        self._said_no_state = False
        self._chunk_algorithm: str | None = None  # the chunks' checksum algorithm, once the server is asked
        self.http = httpx.Client(base_url=self.base_url, headers={"Authorization": f"Bearer {api_key}"},
                                 timeout=timeout, transport=transport)

    def close(self) -> None:
        self.http.close()

    def _validated_answer(self, size: int) -> httpx.Timeout:
        """The timeouts of a request whose answer waits for the server to validate `size` bytes."""
        t = self.http.timeout
        read = None if t.read is None else t.read + size / 2**30 * VALIDATE_S_PER_GIB
        return httpx.Timeout(read, connect=t.connect, write=t.write, pool=t.pool)

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------ transport
    def request(self, method: str, path: str, *, idempotent: bool | None = None, **kw) -> httpx.Response:
        """One call with retries on connection errors and 5xx; raises E4PError on 4xx."""
        url = path if path.startswith(("http://", "https://", "/healthz", "/metrics")) else API + path
        if method == "POST" and idempotent is None:
            kw.setdefault("headers", {}).setdefault("Idempotency-Key", uuid.uuid4().hex)
        last: Exception | None = None
        for attempt in range(self.retries + 1):
            if attempt:
                time.sleep(min(self.backoff * 2 ** (attempt - 1), 10.0))
            try:
                r = self.http.request(method, url, **kw)
            except httpx.TransportError as e:
                if (why := _tls_refusal(e, self.base_url)) is not None:  # no retry mends it
                    raise E4PError(None, why, method, path) from None
                last = e
                continue
            if r.status_code >= 500:
                last = E4PError(r.status_code, _detail(r), method, path)
                continue
            if r.status_code >= 400:
                raise E4PError(r.status_code, _detail(r), method, path)
            return r
        if isinstance(last, E4PError):
            raise last
        raise E4PError(None, f"{last}, {self.retries + 1} tries at {self.base_url} (is e4p serve running there? "
                             "the address is --url, E4P_URL or the config file's url)", method, path)

    def _json(self, method: str, path: str, **kw):
        return self.request(method, path, **kw).json()

    # ------------------------------------------------------------ projects and keys
    def healthz(self) -> dict:
        return self._json("GET", "/healthz")

    def create_project(self, name: str, **settings) -> dict:
        return self._json("POST", "/projects", json={"name": name, **settings})

    def projects(self) -> list[dict]:
        return self._json("GET", "/projects")

    def project(self, name: str) -> dict:
        return self._json("GET", f"/projects/{name}")

    def update_project(self, name: str, **settings) -> dict:
        """Change a project's settings (admin): sigma, n_flow_times, auto_diagnose; the columns and
        action_horizon only while it has no dataset."""
        return self._json("PATCH", f"/projects/{name}", json=settings)

    def delete_project(self, name: str) -> None:
        """Delete a project and everything in it (admin); refused while a job of it is queued or running."""
        self.request("DELETE", f"/projects/{name}")

    def create_key(self, name: str, scopes: list[str], projects: list[str] | None = None) -> dict:
        return self._json("POST", "/keys", json={"name": name, "scopes": scopes, "projects": projects})

    def keys(self) -> list[dict]:
        return self._json("GET", "/keys")

    def revoke_key(self, key_id: int) -> dict:
        return self._json("POST", f"/keys/{key_id}/revoke")

    # ------------------------------------------------------------ datasets
    def upload(self, path: str | Path, project: str, source: str, name: str | None = None, *,
               task_index: int | None = None, resumable: bool = True, chunk_size: int = CHUNK_BYTES,
               progress: bool | None = None) -> dict:
        """Upload a dataset file or folder (a folder is zipped on the fly); returns the dataset.

        Resumable uploads (tus) survive a dropped connection or a restarted
        server, and pick up where they stopped if called again with the same
        file; every chunk carries a checksum (CRC32C where the server takes it,
        else SHA-1, tus's own algorithm), so a chunk corrupted in transit is sent
        again, and the dataset's SHA-256 is checked against the file's.
        `task_index` is the task the file's demos show: given to a file without a
        task_index column (a UMI zarr beside LeRobot data; pt and pm ones default
        to the project's pt task), or renumbering a file's tasks from it (its
        lowest becomes `task_index`).
        """
        path = Path(path)
        if path.is_dir() and (why := not_a_dataset(path)) is not None:
            raise ValueError(f"{path}: {why}")  # before packing and sending what the server would refuse
        if path.exists() and not (path.is_dir() or path.is_file()):
            # a pipe's open() waited for a writer for good; a socket went up as an empty file
            raise ValueError(f"{path}: not a file or folder (a pipe, socket or device): upload the file it holds")
        tmp = None
        try:
            name = name or path.resolve().name  # a folder's own name, not that of the zip it travels in
            if path.is_dir():
                tmp = Path(tempfile.mkdtemp(prefix="e4p-pack-"))
                try:
                    path = pack_folder(path, tmp)
                except OSError as e:
                    if e.errno != errno.ENOSPC:
                        raise
                    # /tmp is often a small tmpfs: the folder's size in RAM is more than it holds
                    raise OSError(e.errno, f"no room in {tmp.parent} to pack {path.name} into one zip before it goes "
                                           "up: set TMPDIR to a folder on a disk with room for it, or zip it "
                                           "there yourself and upload the zip") from None
            if resumable:
                ds, digest = self._tus_upload(path, project, source, name, task_index, chunk_size, progress,
                                              cache_digest=tmp is None)
            else:
                ds, digest = self._post_upload(path, project, source, name, task_index, progress)
            if ds["sha256"] != digest:
                raise E4PError(None, f"server stored sha256 {ds['sha256']} but the file hashes to {digest}",
                               "POST", "upload")
            return ds
        finally:
            if tmp is not None:
                shutil.rmtree(tmp, ignore_errors=True)

    def _hash(self, path: Path, progress) -> str:
        # the digest (the resume key, and what the stored dataset is checked against): on a CPU
        # without SHA instructions a 20 GiB file takes two minutes, so it gets a bar of its own
        with _progress_bar(path.stat().st_size, f"hash {path.name}", progress) as bar:
            return sha256_file(path, bar.update)

    def _post_upload(self, path: Path, project, source, name, task_index, progress) -> tuple[dict, str]:
        digest = self._hash(path, progress)  # the body's Content-Digest, so sent before the body
        size = path.stat().st_size
        bar = _progress_bar(size, f"upload {path.name}", progress)

        class Body:
            """Re-iterable, so that a retry sends the file again from its start."""

            def __iter__(self):
                bar.reset()
                with open(path, "rb") as f:
                    while block := f.read(1 << 20):
                        bar.update(len(block))
                        yield block
                bar.set_postfix_str(VALIDATING)

        task = {"task_index": task_index} if task_index is not None else {}
        headers = {"Content-Digest": f"sha-256=:{base64.b64encode(bytes.fromhex(digest)).decode()}:",
                   # this call's retries get its first answer; a later call is a new upload (the same
                   # bytes get their dataset back by digest, or are stored again if it was deleted)
                   "Idempotency-Key": f"upload-{uuid.uuid4().hex}",
                   "Content-Length": str(size)}
        params = {"source": source, "name": name, **task}
        try:
            ds = self._json("POST", f"/projects/{project}/datasets", params=params, content=Body(),
                            headers=headers, idempotent=True, timeout=self._validated_answer(size))
            bar.set_postfix_str("validated")
            return ds, digest
        finally:
            bar.close()

    def _state(self, name: str) -> dict:
        try:
            return json.loads((self.state_dir / name).read_text())
        except (OSError, json.JSONDecodeError):  # none yet, or a folder this process may not read
            return {}

    def _resume_urls(self) -> dict:
        return self._state(RESUME_URLS)

    def _remember(self, key: str, value: str | None, name: str = RESUME_URLS) -> None:
        """Keep `value` under `key` in the state file `name` (an upload's URL, a file's digest); None forgets it."""
        try:
            self.state_dir.mkdir(parents=True, exist_ok=True)
            # under a lock: a station's uploads side by side (`e4p upload a & e4p upload b`) each read,
            # changed and wrote the file, and one lost the other's entry, so that upload, interrupted,
            # could not resume and started again from its first byte
            with open(self.state_dir / "uploads.lock", "a") as lock:
                if fcntl is not None:
                    fcntl.flock(lock, fcntl.LOCK_EX)
                state = self._state(name)
                state.pop(key, None)  # and put back last: the oldest entries are the first dropped
                if value is not None:
                    state[key] = value
                for old in list(state)[:-MAX_STATE_ENTRIES]:
                    del state[old]
                tmp = (self.state_dir / name).with_suffix(".tmp")
                tmp.write_text(json.dumps(state))
                os.replace(tmp, self.state_dir / name)
        except OSError as e:
            # a station in a container with a read-only home: the upload goes on, as a restart of
            # this process could not resume it; said once (it raised, and no upload could start)
            if not self._said_no_state:
                self._said_no_state = True
                log.warning(f"cannot keep the uploads' resume state in {self.state_dir} ({e.strerror or e}): an "
                            "upload this process does not finish starts again from its first byte; set "
                            "E4P_STATE_DIR to a folder it may write")

    def _tus_upload(self, path: Path, project, source, name, task_index, chunk_size, progress, *,
                    cache_digest: bool) -> tuple[dict, str]:
        size = path.stat().st_size
        tus = {"Tus-Resumable": "1.0.0"}
        # the file's digest is kept while its upload may be resumed: `e4p upload` again after a
        # dropped connection hashed all 20 GiB anew (minutes without SHA instructions) before it
        # asked the server where the upload stood
        ident = _file_identity(path) if cache_digest else None
        digest = self._state(DIGESTS).get(ident) if ident else None
        created = beside = None
        if digest is None:
            # created before the file is hashed: a misspelt project, a key or source refused, a file
            # over the server's limit are told at once, not after the minutes the hash takes
            created = self._tus_create(path, size, project, source, name, task_index, tus)
            if ident is not None and not self._unfinished_of_size(project, source, task_index, size, tus):
                # nothing this station left unfinished could hold these bytes, so their digest (which
                # finds such an upload) is not waited for: it is hashed beside the upload, resumed
                # meanwhile by the file's identity. Hashed first, it held the first byte back 0.66 s
                # a GiB here, and 4-7 s on a CPU without SHA instructions.
                beside = _HashBeside(path, size)
            else:
                try:
                    digest = self._hash(path, progress)
                except BaseException:  # interrupted (Ctrl-C) or unreadable: nothing left open on the server
                    self._tus_terminate(created, tus)
                    raise
                if ident:
                    self._remember(ident, digest, DIGESTS)
        key = self._resume_key(project, source, digest or f"file {ident}", task_index)
        url = None
        try:
            url, offset = self._resumed(key, tus)
            if url is not None and created is not None:
                self._tus_terminate(created, tus)  # an earlier upload of these bytes goes on from its offset
            elif url is None:
                url, offset = created or self._tus_create(path, size, project, source, name, task_index, tus), 0
                self._remember(key, url)
            ds_id = self._tus_send_all(path, url, offset, size, key, tus, chunk_size, progress)
            if beside is not None:
                digest = beside.result(progress)
        except BaseException as e:
            # left to resume: kept under its digest too, as a hashed file's is, so that the same bytes
            # under another name find it and the same file resumes without a hash; a Ctrl-C waits for
            # no hash, so it is kept so only where the digest is already known
            if (beside is not None and url is not None and self._resume_urls().get(key) == url
                    and (isinstance(e, E4PError) or beside.hashed_whole())):
                digest = beside.result(progress)
                self._remember(ident, digest, DIGESTS)
                self._remember(self._resume_key(project, source, digest, task_index), url)
                self._remember(key, None)
            raise
        finally:
            if beside is not None:
                beside.stop()  # Ctrl-C: not the minutes a 20 GiB file's hash may still take
        self._remember(key, None)
        if ident and beside is None:
            self._remember(ident, None, DIGESTS)
        # from the upload's state, which the upload scope may read: GET /datasets/{id} needs `read`,
        # which a station's upload-only key lacks (its dataset was stored, and this raised a 403)
        described = self._upload_state(url).get("dataset")
        return (described if described is not None else self.dataset(int(ds_id))), digest

    def _resume_key(self, project: str, source: str, digest: str, task_index: int | None) -> str:
        """What a station's unfinished upload is kept under: where it goes and its bytes' digest
        (or "file <identity>" while the digest is being hashed)."""
        return f"{self.base_url}|{project}|{source}|{digest}" + (f"|{task_index}" if task_index is not None else "")

    def _resumed(self, key: str, tus: dict) -> tuple[str | None, int | None]:
        """The unfinished upload kept under `key` and the server's offset in it, or (None, None)."""
        url = self._resume_urls().get(key)
        if not url:
            return None, None
        try:
            return url, self._tus_offset(url, tus)
        except E4PError as e:
            if e.status not in (404, 410):
                raise
            return None, None  # the server forgot it (terminated, or finished and cleaned): start again

    def _unfinished_of_size(self, project: str, source: str, task_index: int | None, size: int, tus: dict) -> bool:
        """Whether an upload this station left unfinished, to the same project and source, may hold
        `size` bytes: ones the server forgot are forgotten here too."""
        prefix = self._resume_key(project, source, "", None)
        ends = re.escape(f"|{task_index}") if task_index is not None else ""
        for key, url in self._resume_urls().items():
            if not (key.startswith(prefix) and re.fullmatch("[0-9a-f]{64}" + ends, key[len(prefix):])):
                continue  # elsewhere, or kept by a file's identity (which no other file shares)
            try:
                held = self.request("HEAD", url, headers=tus)
            except E4PError as e:
                if e.status in (404, 410):
                    self._remember(key, None)
                    continue
                return True  # cannot tell: hashed first, as it may be these bytes
            if held.headers.get("Upload-Length") == str(size):
                return True
        return False

    def _tus_send_all(self, path: Path, url: str, offset: int, size: int, key: str, tus: dict, chunk_size: int,
                      progress) -> str:
        """The upload's bytes from `offset` on, until the server names the dataset they became."""
        bar = _progress_bar(size, f"upload {path.name}", progress)
        bar.update(offset)
        try:
            ds_id = self._tus_send(path, url, offset, size, key, tus, chunk_size, bar)
            while ds_id is None:
                # the last answer was lost (a timeout, a restart): the upload's state says what became of it
                ds_id, offset = self._tus_outcome(url, key)
                if ds_id is None:  # its bytes lost with a restart while it was validated: sent again
                    bar.n = offset
                    bar.set_postfix_str("sent again: the server restarted while it validated")
                    ds_id = self._tus_send(path, url, offset, size, key, tus, chunk_size, bar)
            bar.set_postfix_str("validated")
            return ds_id
        finally:
            bar.close()

    def _tus_create(self, path: Path, size: int, project, source, name, task_index, tus: dict) -> str:
        meta = {"project": project, "source": source, "name": name, "filename": path.name,
                **({"task_index": str(task_index)} if task_index is not None else {})}
        enc = ",".join(f"{k} {base64.b64encode(v.encode()).decode()}" for k, v in meta.items())
        r = self.request("POST", "/uploads", idempotent=False,
                         headers={**tus, "Upload-Length": str(size), "Upload-Metadata": enc})
        url = urljoin(f"{self.base_url}{API}/uploads", r.headers["Location"])
        if (under := urlsplit(self.base_url).path) and not url.startswith(self.base_url + "/"):
            # a proxy serving e4p under a path the server was not told of: the chunks (and this key)
            # would go to whatever else the host serves there
            self._tus_terminate(url.replace(url.split(API, 1)[0], self.base_url, 1), tus)
            raise E4PError(None, f"the server named its upload {r.headers['Location']}, outside {self.base_url}: "
                                 f"it is served under {under} and was not told so (set E4P_ROOT_PATH={under} "
                                 "where it runs)", "POST", "/uploads")
        return url

    def _tus_terminate(self, url: str, tus: dict) -> None:
        try:
            self.request("DELETE", url, headers=tus)
        except E4PError:
            pass  # an empty upload the server removes when it expires

    def _tus_send(self, path: Path, url: str, offset: int, size: int, key: str, tus: dict, chunk_size: int,
                  bar) -> str | None:
        """PATCH the file from `offset` to its end; the dataset it became, or None where the answer to
        the last chunk (which names it) was lost."""
        last: httpx.Response | None = None
        stuck = 0  # PATCHes in a row that moved the offset nowhere

        algorithm = self._chunk_checksum(tus)
        checksum = CHUNK_CHECKSUMS[algorithm]

        def load(at: int) -> tuple[int, bytes, str]:
            # no further than the length the upload was created with: a file a recorder still
            # appends to sent its new bytes too, and the server refused that chunk (413) for good
            chunk = os.pread(fd, min(chunk_size, size - at), at)
            return at, chunk, f"{algorithm} {base64.b64encode(checksum(chunk).digest()).decode()}"

        # the next chunk is read and checksummed while this one is on its way: done in turn, they were
        # a tenth of a resumable upload's time on loopback (in SHA-1, ~2 GB/s), the server idle meanwhile
        with open(path, "rb") as f, ThreadPoolExecutor(1, thread_name_prefix="e4p-upload-ahead") as ahead:
            fd = f.fileno()
            next_chunk = ahead.submit(load, offset)
            # at the end already: the server holds every byte but has not taken the upload for
            # validation (it was stopped while it fsynced the last chunk). An empty last chunk makes it
            # do so; without it the client asked the upload's state, "open", in a loop for good.
            while offset < size or (offset == size and last is None):
                at, chunk, check = next_chunk.result()
                if at != offset:  # the server's offset moved elsewhere (a retry): what was read ahead is not it
                    _, chunk, check = load(offset)
                final = offset + len(chunk) == size
                if final:  # its answer waits for the server's validating read
                    bar.set_postfix_str(VALIDATING)
                else:
                    next_chunk = ahead.submit(load, offset + len(chunk))
                try:
                    last = self.http.patch(url, content=_pieces(chunk), headers={
                        **tus, "Upload-Offset": str(offset), "Content-Type": "application/offset+octet-stream",
                        "Content-Length": str(len(chunk)), "Upload-Checksum": check},
                        timeout=self._validated_answer(size) if final else USE_CLIENT_DEFAULT)
                except httpx.TransportError:
                    last = None
                if last is not None and last.status_code == 204:
                    offset = int(last.headers["Upload-Offset"])
                    bar.n = offset
                    bar.refresh()
                    stuck = 0
                    continue
                if last is not None and 400 <= last.status_code < 500 and last.status_code not in (409, 423, 460):
                    # a refused key (revoked, rotated mid-upload) says nothing of the upload, which any key
                    # that may upload to its project resumes: kept, or its bytes were sent again from zero
                    if last.status_code not in (401, 403):
                        self._remember(key, None)
                    raise E4PError(last.status_code, _detail(last), "PATCH", url)
                # lost connection, a 5xx, a wrong offset or a corrupted chunk: ask where we are and go
                # on, backing off as `request` does, and give up (resumable later) when nothing moves:
                # a server answering every PATCH with 507 (its disk full) was sent them in a busy loop
                moved = self._tus_offset(url, tus)
                stuck = 0 if moved > offset else stuck + 1
                offset = moved
                if stuck > self.retries:
                    raise E4PError(last.status_code if last is not None else None,
                                   _detail(last) if last is not None else "no answer", "PATCH",
                                   f"{url} (at byte {offset} of {size}; e4p upload again resumes from there)")
                if stuck:
                    time.sleep(min(self.backoff * 2 ** (stuck - 1), 10.0))
        return last.headers.get("E4P-Dataset-Id") if last is not None else None

    def _chunk_checksum(self, tus: dict) -> str:
        """What the chunks' Upload-Checksum is: the first of CHUNK_CHECKSUMS the server lists (tus
        discovery, asked once), else SHA-1, which every tus server takes (e4p's before CRC32C, a proxy
        that refuses OPTIONS)."""
        if self._chunk_algorithm is None:
            try:
                listed = self.request("OPTIONS", "/uploads", headers=tus).headers.get("Tus-Checksum-Algorithm", "")
            except E4PError as e:
                if e.status is None:  # no server: the upload cannot go on either
                    raise
                listed = ""
            taken = {a.strip() for a in listed.split(",")}
            self._chunk_algorithm = next((a for a in CHUNK_CHECKSUMS if a in taken), "sha1")
        return self._chunk_algorithm

    def _tus_outcome(self, url: str, key: str) -> tuple[str | None, int]:
        """What a complete upload became, asked of the server while it validates the upload (with
        backoff): its dataset, or None and the offset to send from again, where the server lost the
        bytes (restarted while it validated them). A validation that failed raises its 422."""
        delay = self.backoff
        while True:
            state = self._upload_state(url)
            if state["status"] == "finished" and state["dataset_id"] is None:
                self._remember(key, None)  # or the next try would resume this upload, and end here again
                raise E4PError(404, f"upload {state['id']} became a dataset that has been deleted since; upload "
                                    "the file again to store it anew", "GET", url)
            if state["status"] == "finished":
                return str(state["dataset_id"]), state["length"]
            if state["status"] == "failed":
                self._remember(key, None)  # as a 4xx to a PATCH does: sending it again cannot help
                raise E4PError(422, state["error"], "PATCH", url)
            if state["status"] == "open":
                return None, state["offset"]
            time.sleep(delay)  # validating
            delay = min(delay * 2, 5.0)

    def _upload_state(self, url: str) -> dict:
        return self._json("GET", "/uploads/" + url.rstrip("/").rsplit("/", 1)[1])

    def _tus_offset(self, url: str, tus: dict) -> int:
        return int(self.request("HEAD", url, headers=tus).headers["Upload-Offset"])

    def datasets(self, project: str, source: str | None = None) -> list[dict]:
        return self._json("GET", f"/projects/{project}/datasets", params={"source": source} if source else None)

    def dataset(self, dataset_id: int) -> dict:
        return self._json("GET", f"/datasets/{dataset_id}")

    def delete_dataset(self, dataset_id: int) -> None:
        self.request("DELETE", f"/datasets/{dataset_id}")

    # ------------------------------------------------------------ jobs
    def submit(self, project: str, kind: str, params: dict | None = None, **kw) -> dict:
        return self._json("POST", f"/projects/{project}/jobs", json={"kind": kind, "params": params or {}, **kw})

    def diagnose(self, project: str, which: str = "pm", **params) -> dict:
        if which not in ("pm", "tm"):
            raise ValueError("which must be 'pm' or 'tm'")
        return self.submit(project, f"diagnose_{which}", params)

    def train(self, project: str, admission: str | dict = "e4p", **params) -> dict:
        return self.submit(project, "train", {"admission": admission, **params})

    def evaluate(self, project: str, run_id: int, **params) -> dict:
        return self.submit(project, "evaluate", {"run_id": run_id, **params})

    def job(self, job_id: int) -> dict:
        return self._json("GET", f"/jobs/{job_id}")

    def workers(self) -> list[dict]:
        """The worker processes the server has seen in the last day, and whether each is alive (admin)."""
        return self._json("GET", "/workers")

    def jobs(self, project: str | None = None, status: str | None = None, kind: str | None = None,
             limit: int = 100) -> list[dict]:
        q = {k: v for k, v in {"project": project, "status": status, "kind": kind, "limit": limit}.items() if v}
        return self._json("GET", "/jobs", params=q)

    def cancel(self, job_id: int) -> dict:
        return self._json("POST", f"/jobs/{job_id}/cancel", idempotent=False)

    def wait(self, job: dict | int, *, timeout: float | None = None, poll: float = 0.5, max_poll: float = 5.0,
             progress: bool | None = None, on_update: Callable[[dict], None] | None = None,
             check: bool = False) -> dict:
        """Poll a job until it ends (backing off to `max_poll` seconds); returns the final job.
        With `check`, a job that ended other than succeeded raises E4PError with its error.
        A job still queued after 10 s while the server has no worker alive is said so, once
        (on the progress bar, or as a warning of the `e4p.client` logger), and waited for. A
        server that stops answering once it has shown the job (a restart, an upgrade) is said so
        and waited out for up to SERVER_AWAY_GIVE_UP_S: the job runs on in the workers meanwhile."""
        from tqdm import tqdm

        job_id = job["id"] if isinstance(job, dict) else int(job)
        bar = tqdm(total=100, desc=f"job {job_id}", disable=not _show_progress(progress), file=sys.stderr,
                   bar_format="{desc}: {percentage:3.0f}%|{bar}| {postfix}")
        deadline = None if timeout is None else time.monotonic() + timeout

        def tell(say: str) -> None:  # on the progress bar, or as a warning where there is none
            if bar.disable:
                log.warning(say)
            else:
                bar.write(f"e4p: {say}", file=sys.stderr)

        delay = poll
        watch = _NoWorkerWatch(self)
        known = False  # once the server has shown the job, a server away is waited out
        away_since = None
        try:
            while True:
                try:
                    j = self.job(job_id)
                    stranded = watch.stranded(j)
                except E4PError as e:
                    if not known or not (e.status is None or e.status >= 500):
                        raise
                    now = time.monotonic()
                    if away_since is None:
                        away_since = now
                        tell(f"the server stopped answering ({e}); still waiting for job {job_id}")
                    if now - away_since > SERVER_AWAY_GIVE_UP_S or (deadline is not None and now > deadline):
                        raise
                    time.sleep(max_poll)
                    continue
                if away_since is not None:
                    away_since = None
                    tell(f"the server answers again; job {job_id} is {j['status']}")
                known = True
                bar.n = round(100 * j["progress"])
                if stranded:
                    j = {**j, "message": "queued, and no worker is running to take it"}
                    if watch.tell():
                        tell(f"job {job_id} is queued and the server has no worker running: start one "
                             "(`e4p worker`, or `e4p serve --workers 1`) and the job will run")
                bar.set_postfix_str(f"{j['status']}: {j['message']}"[:80])
                if on_update:
                    on_update(j)
                if j["status"] in TERMINAL:
                    if check and j["status"] != "succeeded":
                        raise E4PError(None, f"job {job_id} ({j['kind']}) {j['status']}: {j.get('error')}",
                                       "GET", f"/jobs/{job_id}")
                    return j
                if deadline is not None and time.monotonic() > deadline:
                    raise TimeoutError(f"job {job_id} still {j['status']} after {timeout} s: {j['message']}")
                time.sleep(delay)
                delay = min(delay * 1.5, max_poll)
        finally:
            bar.close()

    # ------------------------------------------------------------ results
    def boundaries(self, project: str) -> dict:
        return self._json("GET", f"/projects/{project}/boundaries")

    def boundary_history(self, project: str, kind: str | None = None) -> list[dict]:
        return self._json("GET", f"/projects/{project}/boundaries/history", params={"kind": kind} if kind else None)

    def curves(self, project: str, kind: str, job_id: int | None = None) -> dict:
        q = {"kind": kind, **({"job_id": job_id} if job_id else {})}
        return self._json("GET", f"/projects/{project}/curves", params=q)

    def post_reliance_curves(self, project: str, t, d_act, d_ctx, **extra) -> dict:
        body = {"t": list(map(float, t)), "d_act": list(map(float, d_act)), "d_ctx": list(map(float, d_ctx)), **extra}
        return self._json("POST", f"/projects/{project}/curves", json=body)

    def post_reliance(self, project: str, result, source: str = "external") -> dict:
        """Make a `diagnose_tm` run here (a lab's own policy probed on its own GPUs) the project's t_tm:
        its curves and bands, from which the server reads t_tm by the same rule, with the interval and
        warnings the curves alone cannot give again. Returns {"curve", "t_tm"}."""
        bands = {k: [float(x) for x in getattr(result, k)] for k in ("d_act_low", "d_act_high", "d_ctx_low",
                                                                     "d_ctx_high")}
        return self.post_reliance_curves(project, result.t, result.d_act, result.d_ctx, **bands, source=source,
                                         t_tm_ci=[float(x) for x in result.t_tm_ci],
                                         warnings=list(result.warnings))

    def admission(self, project: str, format: str = "json"):
        r = self.request("GET", f"/projects/{project}/admission", params={"format": format})
        return r.json() if format == "json" else r.text

    def runs(self, project: str | None = None) -> list[dict]:
        return self._json("GET", "/runs", params={"project": project} if project else None)

    def run(self, run_id: int) -> dict:
        return self._json("GET", f"/runs/{run_id}")

    def delete_run(self, run_id: int) -> None:
        """Delete a run, its loss curve and checkpoint (admin); refused while a job uses it."""
        self.request("DELETE", f"/runs/{run_id}")

    def metrics(self, run_id: int) -> dict:
        """The whole loss curve, following the server's pages."""
        out: dict[str, list] = {"step": [], "loss": [], "val_loss": [], "lr": []}
        after = 0
        while True:
            page = self._json("GET", f"/runs/{run_id}/metrics", params={"after_step": after, "limit": 1000})
            for k in out:
                out[k] += page[k]
            if page["next_after_step"] is None:
                return {"run_id": run_id, **out}
            after = page["next_after_step"]

    def checkpoint(self, run_id: int, dest: str | Path) -> Path:
        """Download a run's policy weights, checking them against the server's SHA-256; `dest` is
        the file, or a folder to put run-<id>.safetensors in (one that exists, or a path written
        with a trailing slash, which is made)."""
        # Path() drops a trailing slash: `--out checkpoints/` wrote a file named checkpoints
        folder = isinstance(dest, str) and dest.endswith(("/", os.sep))
        dest = Path(dest)
        if folder:
            dest.mkdir(parents=True, exist_ok=True)
        if dest.is_dir():  # was "Is a directory: out.part", with the whole download left in out.part
            dest = dest / f"run-{run_id}.safetensors"
        r = self.request("GET", f"/runs/{run_id}/checkpoint")
        want = r.headers["X-Checkpoint-SHA256"]
        if hashlib.sha256(r.content).hexdigest() != want:
            raise E4PError(None, f"checkpoint of run {run_id} arrived corrupted (sha256 mismatch)", "GET", "checkpoint")
        tmp = dest.with_name(dest.name + ".part")
        try:
            tmp.write_bytes(r.content)
            os.replace(tmp, dest)
        except BaseException:
            tmp.unlink(missing_ok=True)  # nothing half-written left beside where it was to go
            raise
        return dest

    def compare(self, project: str, run_ids: list[int]) -> dict:
        return self._json("GET", f"/projects/{project}/runs/compare", params={"ids": ",".join(map(str, run_ids))})


def _detail(r: httpx.Response):
    try:
        return r.json().get("detail", r.text)
    except (ValueError, AttributeError):
        pass
    # not e4p's answer: a proxy's HTML page ("The plain HTTP request was sent to HTTPS port"), by its title
    if "html" in r.headers.get("content-type", "") and (m := re.search(r"<title>(.*?)</title>", r.text, re.S | re.I)):
        return f"{' '.join(m[1].split())} (a page from {r.headers.get('server') or 'something'} in front of e4p)"
    return r.text or r.reason_phrase
