"""Resumable uploads with the real tuspy client, and uploads cut off by a server crash."""

import base64
import gzip
import hashlib
import json
import os
import socket
import time
from email.utils import parsedate_to_datetime

import httpx
import pytest
from tusclient import client as tus

from e4p.data import write_parquet
from e4p.hashing import CHUNK_CHECKSUMS

from ..helpers import ADMIN, Service, make_frames, tus_metadata, tus_url


@pytest.fixture
def running(service):
    service.start_server(workers=0)
    with service.client() as c:
        assert c.post("/projects", json={"name": "p", "action_horizon": 5}).status_code == 201
    return service


def _tus(service):
    return tus.TusClient(service.url + "/api/v1/uploads", headers={"Authorization": f"Bearer {ADMIN}"})


def _meta(**kw):
    return {"project": "p", "source": "pt", "name": "station-upload", "filename": "demo.parquet", **kw}


def test_tus_upload_becomes_a_dataset(running, tmp_path):
    path = write_parquet(make_frames(n_episodes=20), tmp_path / "demo.parquet")
    up = _tus(running).uploader(str(path), chunk_size=4096, metadata=_meta(), upload_checksum=True)
    up.upload()
    with running.client() as c:
        state = c.get("/uploads/" + up.url.rsplit("/", 1)[1]).json()
        assert state["status"] == "finished" and state["offset"] == path.stat().st_size
        ds = c.get(f"/datasets/{state['dataset_id']}").json()
        assert ds["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest() and ds["n_episodes"] == 20
        assert ds["name"] == "station-upload"
    assert _digest_of(running, up.url) == "followed the chunks"  # the file was not read back to hash it


def test_tus_resumes_after_a_server_restart(running, tmp_path):
    path = write_parquet(make_frames(n_episodes=40), tmp_path / "demo.parquet")
    size = path.stat().st_size
    chunk = size // 5
    up = _tus(running).uploader(str(path), chunk_size=chunk, metadata=_meta())
    up.upload_chunk()
    up.upload_chunk()
    url = up.url
    running.server.kill()  # SIGKILL mid-upload
    running.start_server(workers=0)
    resumed = _tus(running).uploader(str(path), url=url, chunk_size=chunk)
    assert resumed.offset == 2 * chunk  # from the server's offset, not from zero
    resumed.upload()
    with running.client() as c:
        state = c.get("/uploads/" + url.rsplit("/", 1)[1]).json()
        assert state["status"] == "finished"
        ds = c.get(f"/datasets/{state['dataset_id']}").json()
        assert ds["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert _digest_of(running, url) == "read back"  # the digest of its first chunks died with the server


def _digest_of(service, url: str) -> str:
    """How the server came by a finished tus upload's SHA-256, from its log."""
    upload_id = url.rsplit("/", 1)[1]
    return next(ev["sha256"] for ev in service.server.events("dataset_upload") if ev.get("upload") == upload_id)


def test_the_digest_that_follows_the_chunks_leaves_out_refused_and_cut_off_ones(running, tmp_path):
    """A chunk refused for its checksum, or cut off and dropped, leaves the digest of the chunks
    before it standing; one cut off whose bytes stay leaves the file to be hashed at the end. Both
    uploads become the file's digest. Chunks over the 4 MiB the writer hands its threads at a time."""
    bodies = [write_parquet(make_frames(n_episodes=400, length=300, d=14, k=14, seed=seed),
                            tmp_path / f"{seed}.parquet").read_bytes() for seed in (0, 1)]
    a, b = len(bodies[0]) // 4, len(bodies[0])
    assert (b - a) // 2 > 5 << 20  # half the chunk, sent before its connection drops, holds a batch

    def headers(at, chunk, checksum):
        return {**_h(), "Content-Type": "application/offset+octet-stream", "Upload-Offset": str(at),
                **({"Upload-Checksum": "sha1 " + base64.b64encode(hashlib.sha1(chunk).digest()).decode()}
                   if checksum else {})}

    def patch(loc, at, chunk, checksum=True):
        return httpx.patch(loc, content=chunk, headers=headers(at, chunk, checksum), timeout=60)

    def cut_off(loc, body, at, chunk, checksum):
        """A PATCH of `chunk` whose connection drops at its middle, then the rest of `body` from
        where the server says the upload stands."""
        head = "".join(f"{k}: {v}\r\n" for k, v in headers(at, chunk, checksum).items())
        with socket.create_connection(("127.0.0.1", running.port)) as sock:
            sock.sendall(f"PATCH /{loc.split('/', 3)[3]} HTTP/1.1\r\nHost: x\r\nContent-Length: {len(chunk)}\r\n"
                         f"{head}\r\n".encode() + chunk[:len(chunk) // 2])
        for _ in range(200):  # until the server has read the disconnect and let go of the upload
            offset = int(httpx.head(loc, headers=_h()).headers["upload-offset"])
            if not checksum and offset == at:  # the batches it keeps have not reached the file yet
                time.sleep(0.05)
                continue
            r = patch(loc, offset, body[offset:])
            if r.status_code not in (409, 423):  # 409: HEAD came while the cut-off chunk was being written
                return offset, r
            time.sleep(0.05)
        raise AssertionError("the cut-off PATCH still holds the upload")

    body = bodies[0]
    dropped = _create(running, len(body))
    assert patch(dropped, 0, body[:a]).status_code == 204
    r = httpx.patch(dropped, content=body[a:b], headers={**headers(a, body[a:b], True), "Upload-Checksum":
                    "sha1 " + base64.b64encode(hashlib.sha1(b"other").digest()).decode()})
    assert r.status_code == 460
    offset, r = cut_off(dropped, body, a, body[a:b], checksum=True)
    assert (offset, r.status_code) == (a, 204)  # dropped whole: an unverifiable chunk
    assert _digest_of(running, dropped) == "followed the chunks"

    body = bodies[1]
    kept = _create(running, len(body), name="cut")
    assert patch(kept, 0, body[:a]).status_code == 204
    offset, r = cut_off(kept, body, a, body[a:b], checksum=False)
    assert a < offset < (a + b) // 2 and r.status_code == 204  # the batches that reached the file stay
    assert _digest_of(running, kept) == "read back"
    with running.client() as c:
        stored = {ds["name"]: ds["sha256"] for ds in c.get("/projects/p/datasets").json()}
    assert stored == {"station-upload": hashlib.sha256(bodies[0]).hexdigest(),
                      "cut": hashlib.sha256(bodies[1]).hexdigest()}


def test_a_followed_digest_is_only_that_of_the_file_as_it_was_left(tmp_path):
    from app.storage import FollowedDigests

    followed, path = FollowedDigests(most=2), tmp_path / "u.part"
    with open(path, "w+b") as f:
        h = followed.extend("u", f.fileno())  # an empty file: a new digest
        f.write(b"first chunk,")
        f.flush()
        h.update(b"first chunk,")
        followed.keep("u", f.fileno(), h)
        h = followed.extend("u", f.fileno())
        h.update(b"not written")  # a copy: the digest kept is the file's as it stands
        assert followed.extend("u", f.fileno()).hexdigest() == hashlib.sha256(b"first chunk,").hexdigest()
        f.write(b" second")
        f.flush()
        assert followed.extend("u", f.fileno()) is None  # bytes it did not take in
        f.truncate(len(b"first chunk,"))  # ... dropped again, by the PATCH that wrote them
        followed.restore("u", f.fileno())
        assert followed.extend("u", f.fileno()).hexdigest() == hashlib.sha256(b"first chunk,").hexdigest()
        os.pwrite(f.fileno(), b"F", 0)  # as long as it was, but written by another since
        os.utime(path, ns=(0, 0))  # its mtime moved, as another writer's would, however coarse the clock
        assert followed.extend("u", f.fileno()) is None
    assert followed.take("u", path) is None
    for name in ("a", "b", "c"):  # past `most`, the oldest is forgotten
        path = tmp_path / f"{name}.part"
        path.write_bytes(name.encode())
        with open(path, "rb") as f:
            followed.keep(name, f.fileno(), hashlib.sha256(name.encode()))
    assert followed.take("a", tmp_path / "a.part") is None
    assert followed.take("c", tmp_path / "c.part") == hashlib.sha256(b"c").hexdigest()
    assert followed.take("c", tmp_path / "c.part") is None  # taken once


def test_a_crash_while_the_last_chunk_is_validated_restarts_the_upload_from_zero(running, tmp_path):
    path = write_parquet(make_frames(n_episodes=40), tmp_path / "demo.parquet")
    chunk = path.stat().st_size // 5
    up = _tus(running).uploader(str(path), chunk_size=chunk, metadata=_meta())
    up.upload_chunk()
    up.upload_chunk()
    upload_id = up.url.rsplit("/", 1)[1]
    # the last chunk's arrival moves the bytes to tmp/ for validation, as here
    validating = running.data_dir / "tmp" / f"tus-{upload_id}.part"
    (running.data_dir / "uploads" / f"{upload_id}.part").rename(validating)
    with running.client() as c:
        state = c.get(f"/uploads/{upload_id}").json()
        assert state["status"] == "validating" and state["offset"] == state["length"]
        r = httpx.patch(up.url, content=b"x", headers=_h(**{"Content-Type": "application/offset+octet-stream",
                                                             "Upload-Offset": str(2 * chunk)}))
        assert r.status_code == 409 and "being validated" in r.json()["detail"]
    running.server.kill()  # ... and the server dies before validation ends
    running.start_server(workers=0)  # the next start empties tmp/: the upload's bytes are gone
    assert not validating.exists()
    resumed = _tus(running).uploader(str(path), url=up.url, chunk_size=chunk)
    assert resumed.offset == 0
    resumed.upload()
    with running.client() as c:
        state = c.get(f"/uploads/{upload_id}").json()
        assert state["status"] == "finished"
        assert c.get(f"/datasets/{state['dataset_id']}").json()["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()


def _h(**kw):
    return {"Authorization": f"Bearer {ADMIN}", "Tus-Resumable": "1.0.0", **kw}


def _create(service, length, **meta):
    headers = _h(**{"Upload-Length": str(length), "Upload-Metadata": tus_metadata(**_meta(**meta))})
    r = httpx.post(service.url + "/api/v1/uploads", headers=headers)
    assert r.status_code == 201, r.text
    return tus_url(service.url, r.headers["location"])


def crc32c_by_the_book(data: bytes) -> int:
    """CRC-32C (Castagnoli, RFC 3720's), bit by bit: the reflected polynomial 0x82F63B78."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0x82F63B78 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def test_a_chunk_is_checked_by_crc32c_where_the_client_sends_it(running, tmp_path):
    assert "crc32c" in httpx.options(running.url + "/api/v1/uploads").headers["tus-checksum-algorithm"].split(",")
    crc = CHUNK_CHECKSUMS["crc32c"]
    assert crc32c_by_the_book(b"123456789") == 0xE3069283  # the catalogue's check value
    h = crc(b"1234")
    h.update(memoryview(b"56789"))
    assert h.digest() == (0xE3069283).to_bytes(4, "big")  # big-endian, as Google Cloud Storage sends it

    body = write_parquet(make_frames(), tmp_path / "a.parquet").read_bytes()
    loc = _create(running, len(body))
    patch = _h(**{"Content-Type": "application/offset+octet-stream"})

    def checksum(chunk: bytes) -> str:
        return "crc32c " + base64.b64encode(crc32c_by_the_book(chunk).to_bytes(4, "big")).decode()

    r = httpx.patch(loc, content=body[:100], headers={**patch, "Upload-Offset": "0", "Upload-Checksum": checksum(b"x")})
    assert r.status_code == 460 and httpx.head(loc, headers=_h()).headers["upload-offset"] == "0"
    r = httpx.patch(loc, content=body[:100], headers={**patch, "Upload-Offset": "0", "Upload-Checksum": "crc32 AAAAAA=="})
    assert r.status_code == 400 and "'crc32c'" in r.json()["detail"]  # what it takes, named
    r = httpx.patch(loc, content=body[:100], headers={**patch, "Upload-Offset": "0", "Upload-Checksum": checksum(body[:100])})
    assert r.status_code == 204 and r.headers["upload-offset"] == "100"
    r = httpx.patch(loc, content=body[100:], headers={**patch, "Upload-Offset": "100",
                                                      "Upload-Checksum": checksum(body[100:])}, timeout=60)
    assert r.status_code == 204, r.text
    with running.client() as c:
        assert c.get(f"/datasets/{r.headers['e4p-dataset-id']}").json()["sha256"] == hashlib.sha256(body).hexdigest()


def test_tus_protocol_errors(running, tmp_path):
    body = write_parquet(make_frames(), tmp_path / "a.parquet").read_bytes()
    loc = _create(running, len(body))
    patch = _h(**{"Content-Type": "application/offset+octet-stream", "Upload-Offset": "0"})
    bad_sum = "sha1 " + base64.b64encode(hashlib.sha1(b"other").digest()).decode()
    r = httpx.patch(loc, content=body[:100], headers={**patch, "Upload-Checksum": bad_sum})
    assert r.status_code == 460
    assert httpx.head(loc, headers=_h()).headers["upload-offset"] == "0"  # the bad chunk was dropped
    r = httpx.patch(loc, content=body[:100], headers={**patch, "Upload-Offset": "50"})
    assert r.status_code == 409 and "resume from there" in r.json()["detail"]
    r = httpx.patch(loc, content=body[:100], headers={**patch, "Tus-Resumable": "0.2"})
    assert r.status_code == 412
    r = httpx.patch(loc, content=gzip.compress(body[:100]), headers={**patch, "Content-Encoding": "gzip"})
    assert r.status_code == 415 and "send the file's own bytes" in r.json()["detail"]
    assert r.headers["tus-resumable"] == "1.0.0"  # tus: on every answer but OPTIONS's, errors included
    refused = httpx.head(loc, headers={**_h(), "Authorization": "Bearer nope"})
    assert (refused.status_code, refused.headers["tus-resumable"]) == (401, "1.0.0")
    assert httpx.head(loc, headers=_h()).headers["upload-offset"] == "0"  # nothing of it was kept
    # "²" passes str.isdigit but not int(): a clear 400, not a 500
    r = httpx.patch(loc, content=body[:100], headers={**patch, "Upload-Offset": "\xb2".encode("latin-1")})
    assert r.status_code == 400 and "Upload-Offset" in r.json()["detail"] and r.headers["tus-resumable"] == "1.0.0"
    meta = tus_metadata(project="p", source="pt")
    r = httpx.post(running.url + "/api/v1/uploads", headers=_h(**{"Upload-Length": "\xb2".encode("latin-1"),
                                                                   "Upload-Metadata": meta}))
    assert r.status_code == 400 and "Upload-Length" in r.json()["detail"]
    for concat in ("partial", f"final;{loc}"):  # tus-js-client's parallelUploads: parts, then their sum
        r = httpx.post(running.url + "/api/v1/uploads", headers=_h(**{"Upload-Concat": concat, "Upload-Metadata": meta,
                                                                       **({"Upload-Length": "100"} if concat == "partial"
                                                                          else {})}))
        assert r.status_code == 400 and "parallelUploads 1" in r.json()["detail"], (concat, r.text)
    r = httpx.patch(loc, content=body + b"extra", headers=patch)
    assert r.status_code == 413
    opts = httpx.options(running.url + "/api/v1/uploads", headers=_h())
    assert "checksum" in opts.headers["tus-extension"] and "termination" in opts.headers["tus-extension"]
    r = httpx.delete(loc, headers=_h())
    assert r.status_code == 204
    assert httpx.head(loc, headers=_h()).status_code == 404
    r = httpx.post(running.url + "/api/v1/uploads", headers=_h(**{"Upload-Length": str(2**50),
                                                                   "Upload-Metadata": meta}))
    assert r.status_code == 413


def test_tus_invalid_file_is_refused_at_the_end(running, tmp_path):
    body = b"this is not a dataset" * 10
    loc = _create(running, len(body))
    r = httpx.patch(loc, content=body, headers=_h(**{"Content-Type": "application/offset+octet-stream",
                                                      "Upload-Offset": "0"}))
    assert r.status_code == 422 and r.json()["detail"]["file"] == "demo.parquet"
    with running.client() as c:
        assert c.get("/projects/p/datasets").json() == []
        assert c.get("/uploads/" + loc.rsplit("/", 1)[1]).json()["status"] == "failed"
    assert list((running.data_dir / "tmp").iterdir()) == []
    # a client that lost that answer asks again (HEAD says offset 0) and is told the same, not a bare
    # 409 it would take for a wrong offset and retry forever
    assert httpx.head(loc, headers=_h()).headers["upload-offset"] == "0"
    again = httpx.patch(loc, content=body, headers=_h(**{"Content-Type": "application/offset+octet-stream",
                                                          "Upload-Offset": "0"}))
    assert again.status_code == 422 and again.json()["detail"] == r.json()["detail"]


def test_server_killed_mid_upload_leaves_nothing(running):
    def slow_body():
        for _ in range(40):
            yield b"\0" * 2**20
            time.sleep(0.02)

    import threading

    def send():
        try:
            httpx.post(running.url + "/api/v1/projects/p/datasets?source=pt", content=slow_body(),
                       headers={"Authorization": f"Bearer {ADMIN}"}, timeout=30)
        except httpx.HTTPError:
            pass

    t = threading.Thread(target=send)
    t.start()
    tmp = running.data_dir / "tmp"
    deadline = time.time() + 20
    while time.time() < deadline and not any(p.stat().st_size > 4 * 2**20 for p in tmp.iterdir()):
        time.sleep(0.05)
    assert any(tmp.iterdir()), "the upload never started streaming"
    running.server.kill()
    t.join(30)
    running.start_server(workers=0)  # the next start cleans tmp/
    assert list(tmp.iterdir()) == []
    assert not any(p.is_file() for p in (running.data_dir / "blobs").rglob("*"))
    with running.client() as c:
        assert c.get("/projects/p/datasets").json() == []


def test_uploads_say_when_they_expire(running, tmp_path):
    body = write_parquet(make_frames(), tmp_path / "a.parquet").read_bytes()
    opts = httpx.options(running.url + "/api/v1/uploads", headers=_h())
    assert "expiration" in opts.headers["tus-extension"].split(",")
    r = httpx.post(running.url + "/api/v1/uploads", headers=_h(**{"Upload-Length": str(len(body)),
                                                                   "Upload-Metadata": tus_metadata(**_meta())}))
    week = 7 * 24 * 3600  # the default E4P_UPLOAD_EXPIRY_HOURS
    assert abs(parsedate_to_datetime(r.headers["upload-expires"]).timestamp() - (time.time() + week)) < 60
    loc = tus_url(running.url, r.headers["location"])
    r = httpx.patch(loc, content=body[:100], headers=_h(**{"Content-Type": "application/offset+octet-stream",
                                                           "Upload-Offset": "0"}))
    assert r.status_code == 204 and abs(parsedate_to_datetime(r.headers["upload-expires"]).timestamp()
                                        - (time.time() + week)) < 60
    assert httpx.head(loc, headers=_h()).headers["upload-expires"] == r.headers["upload-expires"]
    with running.client() as c:
        assert c.get("/uploads/" + loc.rsplit("/", 1)[1]).json()["expires_at"].endswith("Z")


def test_an_abandoned_upload_expires_and_frees_its_disk(tmp_path):
    """A station that stops mid-upload and never comes back: after E4P_UPLOAD_EXPIRY_HOURS without
    a byte its part file and row go, by the API's own sweep; an upload still being sent stays."""
    svc = Service(tmp_path / "var", E4P_UPLOAD_EXPIRY_HOURS=3 / 3600)  # 3 s; the sweep runs every second
    try:
        svc.start_server(workers=0)
        with svc.client() as c:
            assert c.post("/projects", json={"name": "p", "action_horizon": 5}).status_code == 201
        body = write_parquet(make_frames(n_episodes=20), tmp_path / "a.parquet").read_bytes()
        patch = {"Content-Type": "application/offset+octet-stream"}
        abandoned, asked, alive = (_create(svc, len(body)) for _ in range(3))
        for loc in (abandoned, asked, alive):
            assert httpx.patch(loc, content=body[:1000], headers=_h(**patch, **{"Upload-Offset": "0"})).status_code == 204
        parts = {loc: svc.data_dir / "uploads" / f"{loc.rsplit('/', 1)[1]}.part" for loc in (abandoned, asked, alive)}
        assert all(p.stat().st_size == 1000 for p in parts.values())
        sent = 1000
        t0 = time.time()
        while time.time() - t0 < 6:  # `alive` gets a chunk every second, the others nothing
            time.sleep(1)
            r = httpx.patch(alive, content=body[sent:sent + 1000], headers=_h(**patch, **{"Upload-Offset": str(sent)}))
            assert r.status_code == 204, r.text
            sent += 1000
        assert not parts[abandoned].exists() and not parts[asked].exists()  # swept without being asked
        assert httpx.head(abandoned, headers=_h()).status_code == 404
        r = httpx.patch(asked, content=body[1000:2000], headers=_h(**patch, **{"Upload-Offset": "1000"}))
        assert r.status_code == 404 and "expired" in r.json()["detail"]
        assert not parts[asked].exists()  # the PATCH left no file behind
        r = httpx.patch(alive, content=body[sent:], headers=_h(**patch, **{"Upload-Offset": str(sent)}))
        assert r.status_code == 204 and "e4p-dataset-id" in r.headers  # finished: a dataset
        # both by the sweep, in one or two of its rounds (they went quiet a PATCH apart)
        assert sum(json.loads(line)["count"] for line in svc.server.output().splitlines()
                   if "uploads_expired" in line) == 2
    finally:
        svc.close()


def test_an_upload_asked_for_after_it_expired_is_410(tmp_path):
    """Between two sweeps, the upload's own next request finds it expired: 410 with the reason."""
    svc = Service(tmp_path / "var", E4P_UPLOAD_EXPIRY_HOURS=1)  # sweeps an hour apart: only the request sees it
    try:
        svc.start_server(workers=0)
        with svc.client() as c:
            assert c.post("/projects", json={"name": "p", "action_horizon": 5}).status_code == 201
        loc = _create(svc, 5000)
        part = svc.data_dir / "uploads" / f"{loc.rsplit('/', 1)[1]}.part"
        hours_ago = time.time() - 2 * 3600
        os.utime(part, (hours_ago, hours_ago))  # its last byte arrived two hours ago
        r = httpx.head(loc, headers=_h())
        assert r.status_code == 410 and not part.exists()
        with svc.client() as c:
            assert c.get("/uploads/" + loc.rsplit("/", 1)[1]).status_code == 404
        r = httpx.patch(loc, content=b"x", headers=_h(**{"Content-Type": "application/offset+octet-stream",
                                                         "Upload-Offset": "0"}))
        assert r.status_code == 404 and not part.exists()
    finally:
        svc.close()
