"""One-shot uploads: formats, dedup, idempotency, and bad input as a new user sends it."""

import base64
import gzip
import hashlib
import io
import subprocess
import tarfile
import time
import zipfile
from concurrent.futures import ThreadPoolExecutor
from datetime import timedelta

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select, update

from app.db import get_database
from app.idempotency import KEEP_HOURS
from app.main import create_app
from app.models import IdempotencyRecord, utcnow
from e4p.client import Client, E4PError
from e4p.data import Frames, write_lerobot, write_parquet, write_zarr, zip_folder

from ..helpers import ADMIN, Service, make_frames, pg_database_or_skip, tus_metadata, tus_url, wait_until


@pytest.fixture
def project(api):
    assert api.post("/projects", json={"name": "p", "action_horizon": 5}).status_code == 201
    return "p"


def parquet_bytes(tmp_path, frames=None, name="a.parquet") -> bytes:
    return write_parquet(frames or make_frames(), tmp_path / name).read_bytes()


def stored(api):
    s = api.app_settings
    blobs = [p for p in (s.blobs_dir / "sha256").glob("*/*")]
    tmp = list(s.tmp_dir.iterdir())
    return len(api.get("/projects/p/datasets").json()), blobs, tmp


def upload(api, body, source="pt", name="demo", headers=None, project="p"):
    return api.post(f"/projects/{project}/datasets", params={"source": source, "name": name}, content=body,
                    headers=headers or {})


def test_parquet_upload_describes_and_dedups(api, project, tmp_path):
    body = parquet_bytes(tmp_path)
    r = upload(api, body)
    assert r.status_code == 201, r.text
    ds = r.json()
    assert ds["sha256"] == hashlib.sha256(body).hexdigest() and ds["size_bytes"] == len(body)
    assert (ds["n_episodes"], ds["n_frames"], ds["format"], ds["project"]) == (4, 120, "parquet", "p")
    assert ds["features"]["action"]["shape"] == [3]
    assert len(ds["stats"]["action_stats"]["mean"]) == 3
    again = upload(api, body)
    assert again.status_code == 200 and again.json()["id"] == ds["id"]
    # the same bytes as another source: a station's wrong --source (as pt and pm they would be
    # indistinguishable: t_pm 0, pm admitted everywhere), refused naming the dataset that holds them
    r = upload(api, body, source="pm")
    assert r.status_code == 409, r.text
    assert r.json()["detail"]["msg"].startswith(f"these bytes are already pt dataset {ds['id']} ('demo') of project "
                                                "'p'; one recording cannot also be pm")
    assert len(api.get("/projects/p/datasets").json()) == 1 and list(api.app_settings.tmp_dir.iterdir()) == []
    assert api.get(f"/datasets/{ds['id']}").json()["name"] == "demo"
    blob = api.app_settings.blobs_dir / "sha256" / ds["sha256"][:2] / ds["sha256"]
    assert blob.read_bytes() == body
    assert api.delete(f"/datasets/{ds['id']}").status_code == 204  # relabelled: delete, upload again
    assert upload(api, body, source="pm").status_code == 201


@pytest.mark.parametrize("fmt", ["lerobot-v3.0", "lerobot-v2.1", "zarr"])
def test_archive_formats(api, project, tmp_path, fmt):
    frames = make_frames()
    if fmt == "zarr":
        path = write_zarr(frames, tmp_path / "dataset.zarr.zip")
        api.post("/projects", json={"name": "z", "action_horizon": 5, "context_keys": ["state"]})
        r = upload(api, path.read_bytes(), project="z")
    else:
        root = write_lerobot(frames, tmp_path / "ds", version=fmt.split("-")[1])
        r = upload(api, zip_folder(root, tmp_path / "ds.zip").read_bytes())
    assert r.status_code == 201, r.text
    assert r.json()["format"] == fmt and r.json()["n_episodes"] == 4
    assert list(api.app_settings.tmp_dir.iterdir()) == []


def test_a_source_at_another_frame_rate_is_refused_naming_both_rates(api, project, tmp_path):
    def lerobot(seed, fps):
        root = write_lerobot(make_frames(seed=seed), tmp_path / f"ds{seed}", fps=fps)
        return zip_folder(root, tmp_path / f"ds{seed}.zip").read_bytes()

    pt = upload(api, lerobot(1, 30))
    assert pt.status_code == 201 and pt.json()["fps"] == 30.0
    # a UMI gripper's 60 fps beside 30 fps teleop: a chunk of 5 frames is half the motion
    r = upload(api, lerobot(2, 60), source="pm", name="umi.zip")
    assert r.status_code == 422, r.text
    assert r.json()["detail"] == {
        "msg": f"this dataset is recorded at 60 fps but the project's pt dataset {pt.json()['id']} at 30 fps: a chunk "
               "of 5 frames would span 0.08 s of motion here and 0.17 s there, so the sources would differ by speed "
               "alone. Resample it to 30 fps (every 2nd frame of each episode) before uploading (file 'umi.zip')",
        "file": "umi.zip", "column": None, "row": None}
    assert stored(api)[0] == 1 and list(api.app_settings.tmp_dir.iterdir()) == []
    r = upload(api, lerobot(5, 20), source="pm", name="slow.zip")  # no whole step from 20 to 30
    assert r.status_code == 422 and "Resample it to 30 fps before uploading" in r.json()["detail"]["msg"]
    # NTSC's 29.97 is 30; a buffer without times is not checked (and says it has no rate)
    ntsc = upload(api, lerobot(3, 29.97), source="pm")
    assert ntsc.status_code == 201 and ntsc.json()["fps"] == pytest.approx(29.97)
    untimed = write_zarr(make_frames(seed=4), tmp_path / "c.zarr.zip").read_bytes()
    r = api.post("/projects/p/datasets", params={"source": "tm", "name": "c", "task_index": 1}, content=untimed)
    assert r.status_code == 201, r.text
    assert r.json()["fps"] is None


def test_a_dataset_of_another_layout_is_told_what_differs_and_only_that(api, project, tmp_path):
    assert upload(api, parquet_bytes(tmp_path)).status_code == 201  # 3 action values, 2 context, no task_index
    cases = {  # a 4-D action was told to give task_index, which the project's data has not and needs not
        "action": (make_frames(d=4, seed=1), "its action ('action') must hold their 3 values per frame"),
        "context": (make_frames(k=5, seed=2), "its context ('observation.state') must hold their 2 values "
                                              "besides task_index"),
    }
    for what, (frames, said) in cases.items():
        r = upload(api, parquet_bytes(tmp_path, frames, f"{what}.parquet"), source="pm", name=what)
        msg = r.json()["detail"]["msg"]
        assert r.status_code == 422 and said in msg and "task_index=N" not in msg and msg.count(";") == 1, msg
    r = upload(api, parquet_bytes(tmp_path, make_frames(d=1, k=1, seed=4), "one.parquet"), source="pm", name="one")
    assert r.json()["detail"]["msg"].startswith("this dataset has 1 action value and 1 context value per frame"), r.text
    task = write_lerobot(make_frames(seed=3), tmp_path / "tasked", task_id=0)
    r = upload(api, zip_folder(task, tmp_path / "tasked.zip").read_bytes(), source="pm", name="tasked")
    msg = r.json()["detail"]["msg"]
    assert r.status_code == 422 and "share one layout: drop its task_index column, which the project's datasets " \
                                    "lack" in msg, msg
    assert len(api.get("/projects/p/datasets").json()) == 1


def test_content_digest_and_idempotency_key(api, project, tmp_path):
    body = parquet_bytes(tmp_path)
    good = "sha-256=:" + base64.b64encode(hashlib.sha256(body).digest()).decode() + ":"
    r = upload(api, body, headers={"Content-Digest": good, "Idempotency-Key": "k1"})
    assert r.status_code == 201
    r2 = upload(api, body, headers={"Content-Digest": good, "Idempotency-Key": "k1"})
    assert r2.status_code == 201 and r2.json() == r.json() and r2.headers["idempotent-replayed"] == "true"
    # the dataset deleted, the same upload with the same key (a station keying by the file's digest) is
    # stored again, not told of the deleted dataset, and under a new id (SQLite gave the deleted one's)
    assert api.delete(f"/datasets/{r.json()['id']}").status_code == 204
    r3 = upload(api, body, headers={"Content-Digest": good, "Idempotency-Key": "k1"})
    assert r3.status_code == 201 and "idempotent-replayed" not in r3.headers, r3.text
    assert r3.json()["id"] > r.json()["id"]
    assert api.get(f"/datasets/{r3.json()['id']}").json()["sha256"] == r.json()["sha256"]
    assert [d["id"] for d in api.get("/projects/p/datasets").json()] == [r3.json()["id"]]
    r4 = upload(api, body, headers={"Content-Digest": good, "Idempotency-Key": "k1"})  # its retry: replayed
    assert r4.json() == r3.json() and r4.headers["idempotent-replayed"] == "true"
    # a day later the answer is forgotten (the server's sweep, at its start and hourly): the same key
    # acts again, here answered by the stored bytes' dataset
    db = get_database(api.app_settings.db_url)
    with db.write() as s:
        s.execute(update(IdempotencyRecord).values(created_at=utcnow() - timedelta(hours=KEEP_HOURS, minutes=1)))
    with TestClient(create_app(api.app_settings), base_url="http://testserver/api/v1",
                    headers={"Authorization": f"Bearer {ADMIN}"}):
        def kept():
            with db.read() as s:
                return s.scalars(select(IdempotencyRecord)).all()
        wait_until(lambda: not kept(), 10, "the sweep")
    r5 = upload(api, body, headers={"Content-Digest": good, "Idempotency-Key": "k1"})
    assert r5.status_code == 200 and "idempotent-replayed" not in r5.headers and r5.json()["id"] == r3.json()["id"]
    # another file under the same key is refused, not answered with the first one's dataset
    other = parquet_bytes(tmp_path, make_frames(n_episodes=3, seed=9), "b.parquet")
    other_digest = "sha-256=:" + base64.b64encode(hashlib.sha256(other).digest()).decode() + ":"
    r6 = upload(api, other, headers={"Content-Digest": other_digest, "Idempotency-Key": "k1"})
    assert r6.status_code == 422 and "a different body" in r6.json()["detail"], r6.text


def _zip(entries: dict) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries.items():
            zf.writestr(name, data)
    return buf.getvalue()


def _bad_parquet(tmp_path, mutate) -> bytes:
    f = make_frames()
    cols = {"action": [list(a) for a in f.actions], "observation.state": [list(c) for c in f.context],
            "episode_index": f.episode, "frame_index": f.frame_index}
    mutate(cols)
    pq.write_table(pa.table(cols), tmp_path / "bad.parquet")
    return (tmp_path / "bad.parquet").read_bytes()


def _nan(cols):
    cols["action"][12][0] = float("nan")


def _inf(cols):
    cols["action"][3][2] = float("inf")


def _gap(cols):
    cols["frame_index"] = cols["frame_index"].copy()
    cols["frame_index"][40:60] += 1


BAD = {
    "truncated parquet": (lambda tp: parquet_bytes(tp)[:700], {}, 422, "not a readable Parquet file"),
    "zip with ../": (lambda tp: _zip({"../../evil.parquet": b"x"}), {}, 422, "climbs out"),
    "zip with absolute path": (lambda tp: _zip({"/tmp/evil.parquet": b"x"}), {}, 422, "absolute path"),
    "zip bomb": (lambda tp: _zip({"data/chunk-000/file-000.parquet": b"\0" * (60 * 2**20)}), {}, 422, "zip bomb"),
    # one path both a file and a folder: unpacking failed on the folder's mkdir, a 500
    "zip with a file where a folder is": (lambda tp: _zip({"ds/data": b"x", "ds/data/chunk-000/file-000.parquet": b"y"}),
                                          {}, 422, "which the archive also holds as a file"),
    "no action column": (lambda tp: _bad_parquet(tp, lambda c: c.pop("action")), {}, 422, "required column"),
    "nan action": (lambda tp: _bad_parquet(tp, _nan), {}, 422, "NaN or infinite"),
    "inf action": (lambda tp: _bad_parquet(tp, _inf), {}, 422, "NaN or infinite"),
    "frame gap": (lambda tp: _bad_parquet(tp, _gap), {}, 422, "frame gap in episode 1"),
    "bad source": (lambda tp: parquet_bytes(tp), {"source": "px"}, 422, "source must be one of pt, pm, tm"),
    "unknown project": (lambda tp: parquet_bytes(tp), {"project": "nope"}, 404, "no project named 'nope'"),
    "digest mismatch": (lambda tp: parquet_bytes(tp), {"headers": {"Content-Digest": "sha-256=:" + base64.b64encode(
        b"\0" * 32).decode() + ":"}}, 400, "the upload was corrupted in transit"),
    # cut short in transit: the digest of the whole file decides it (400), not the broken Parquet
    "truncated body with its digest": (lambda tp: parquet_bytes(tp)[:700], {"digest_of": parquet_bytes},
                                       400, "the upload was corrupted in transit"),
    "malformed digest": (lambda tp: parquet_bytes(tp), {"headers": {"Content-Digest": "md5=abc"}}, 400, "sha-256"),
    "empty body": (lambda tp: b"", {}, 422, "body is empty"),
    "non-utf8 name": (lambda tp: parquet_bytes(tp), {"name": b"caf\xe9".decode("latin-1").encode("latin-1")}, 422,
                      "UTF-8"),
    "not a dataset": (lambda tp: b"hello, this is text", {}, 422, "not a Parquet file, zip or tar"),
    # curl's two form modes, as a new user first tries them: -F file=@pt.parquet, -d @pt.parquet
    "multipart form (curl -F)": (lambda tp: b"--x\r\nContent-Disposition: form-data; name=file\r\n\r\n"
                                 + parquet_bytes(tp) + b"\r\n--x--\r\n",
                                 {"headers": {"Content-Type": "multipart/form-data; boundary=x"}}, 415,
                                 "curl --data-binary @FILE"),
    # a station's HTTP library compressing the body: stored as it came, it read as "not a Parquet file"
    "gzip-encoded body": (lambda tp: gzip.compress(parquet_bytes(tp)), {"headers": {"Content-Encoding": "gzip"}},
                          415, "Content-Encoding 'gzip' is not taken: send the file's own bytes"),
    "form data (curl -d)": (lambda tp: parquet_bytes(tp).replace(b"\n", b"").replace(b"\r", b""),
                            {"headers": {"Content-Type": "application/x-www-form-urlencoded"}}, 422,
                            "curl -d @FILE drops a file's newline bytes"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_refused_and_leaves_nothing(api, project, tmp_path, case):
    make_body, kw, status, message = BAD[case]
    body = make_body(tmp_path)
    if case == "non-utf8 name":
        # raw percent-encoded Latin-1 byte in the query string, as a misconfigured station sends it
        r = api.post("/projects/p/datasets?source=pt&name=caf%E9", content=body)
    else:
        headers = kw.get("headers")
        if "digest_of" in kw:
            headers = {"Content-Digest": "sha-256=:" + base64.b64encode(hashlib.sha256(
                kw["digest_of"](tmp_path)).digest()).decode() + ":"}
        r = upload(api, body, source=kw.get("source", "pt"), headers=headers, project=kw.get("project", "p"))
    assert r.status_code == status, r.text
    if case == "gzip-encoded body":
        assert r.headers["accept-encoding"] == "identity"
    detail = r.json()["detail"]
    assert message in (detail if isinstance(detail, str) else detail["msg"])
    n, blobs, tmp = stored(api)
    assert (n, blobs, tmp) == (0, [], [])
    assert api.get("/healthz").status_code == 200


def test_a_file_sent_whole_as_form_data_is_taken_and_its_errors_carry_no_curl_hint(api, project, tmp_path):
    # curl --data-binary @FILE labels the body form data, as curl -d does: only a body stripped of
    # every newline byte is curl -d's; a file sent whole is read, and its errors are its own
    form = {"Content-Type": "application/x-www-form-urlencoded"}
    r = upload(api, _bad_parquet(tmp_path, lambda c: c.pop("action")), headers=form)
    assert r.status_code == 422 and "required column" in r.json()["detail"]["msg"]
    assert "curl" not in r.json()["detail"]["msg"]
    r = upload(api, parquet_bytes(tmp_path), headers=form)
    assert r.status_code == 201 and r.json()["n_episodes"] == 4, r.text


def test_invalid_dataset_error_names_file_column_row(api, project, tmp_path):
    r = upload(api, _bad_parquet(tmp_path, _nan), name="station-7.parquet")
    d = r.json()["detail"]
    assert (d["file"], d["column"], d["row"]) == ("station-7.parquet", "action", 12)


def test_body_over_the_limit_is_413(api, project, tmp_path):
    api.app_settings.max_upload_bytes = 1000  # the app reads its settings object per request
    r = upload(api, parquet_bytes(tmp_path))
    assert r.status_code == 413 and "upload limit" in r.json()["detail"]
    assert stored(api) == (0, [], [])


def test_delete_dataset_removes_unshared_blob(api, project, tmp_path):
    body = parquet_bytes(tmp_path)
    assert api.post("/projects", json={"name": "q", "action_horizon": 5}).status_code == 201
    a = upload(api, body).json()
    b = upload(api, body, project="q").json()  # the same bytes in another project: one blob
    blob = api.app_settings.blobs_dir / "sha256" / a["sha256"][:2] / a["sha256"]
    assert api.delete(f"/datasets/{a['id']}").status_code == 204
    assert blob.exists()  # still held by b
    assert api.delete(f"/datasets/{b['id']}").status_code == 204
    assert not blob.exists()
    assert api.get(f"/datasets/{a['id']}").status_code == 404


def _in_pieces(body: bytes, size: int = 100_000):
    for i in range(0, len(body), size):
        yield body[i:i + size]


def test_a_body_of_many_write_batches_is_stored_byte_for_byte(api, project, tmp_path):
    # the body is written and hashed in 4 MiB batches off the event loop; streamed without a
    # Content-Length in 100 kB pieces, as a station's chunked upload arrives
    body = parquet_bytes(tmp_path, make_frames(n_episodes=100, length=300, d=64, k=32))
    assert len(body) > 3 * (4 << 20)
    digest = base64.b64encode(hashlib.sha256(body).digest()).decode()
    r = upload(api, _in_pieces(body), headers={"Content-Digest": f"sha-256=:{digest}:"})
    assert r.status_code == 201, r.text
    ds = r.json()
    assert ds["n_frames"] == 30000 and ds["sha256"] == hashlib.sha256(body).hexdigest()
    assert (api.app_settings.blobs_dir / "sha256" / ds["sha256"][:2] / ds["sha256"]).read_bytes() == body
    assert list(api.app_settings.tmp_dir.iterdir()) == []


def test_a_chunked_body_that_passes_the_limit_midway_leaves_nothing(api, project, tmp_path):
    body = parquet_bytes(tmp_path, make_frames(n_episodes=100, length=300, d=64, k=32))
    api.app_settings.max_upload_bytes = 9 << 20  # past two write batches, no Content-Length to refuse it early
    r = upload(api, _in_pieces(body))
    assert r.status_code == 413 and "upload limit" in r.json()["detail"]
    assert stored(api) == (0, [], [])


@pytest.fixture(params=["sqlite", "postgres"])
def served(request, tmp_path):
    """A real server (no worker) on SQLite, and on the machine's PostgreSQL where it is reachable."""
    env = {}
    if request.param == "postgres":
        env["E4P_DATABASE_URL"], drop = pg_database_or_skip()
    svc = Service(tmp_path / "var", **env)
    try:
        yield svc.start_server(workers=0)
    finally:
        svc.close()
        if request.param == "postgres":
            drop()


def test_deleting_a_dataset_while_its_bytes_upload_elsewhere_never_loses_the_blob(served, tmp_path):
    # Real server, real concurrency. Without the blob lock the delete's "no dataset holds these
    # bytes" count could fall between the upload finding the blob present and recording its row:
    # 2 of 60 rounds here then left a dataset whose blob was gone.
    body = parquet_bytes(tmp_path)
    sha = hashlib.sha256(body).hexdigest()
    blob = served.data_dir / "blobs" / "sha256" / sha[:2] / sha
    with served.client() as c:
        for p in ("p1", "p2"):
            r = c.post("/projects", json={"name": p, "action_horizon": 5, "auto_diagnose": False})
            assert r.status_code == 201
        for _ in range(60):
            first = c.post("/projects/p1/datasets", params={"source": "pt"}, content=body).json()["id"]
            with served.client() as c1, served.client() as c2, ThreadPoolExecutor(2) as pool:
                deleted = pool.submit(c1.delete, f"/datasets/{first}")
                second = pool.submit(c2.post, "/projects/p2/datasets", params={"source": "pt"}, content=body)
                assert deleted.result().status_code == 204 and second.result().status_code == 201
            assert blob.exists() and hashlib.sha256(blob.read_bytes()).hexdigest() == sha
            assert c.delete(f"/datasets/{second.result().json()['id']}").status_code == 204
            assert not blob.exists()  # the last holder's delete does remove it


def _tus_upload(api, body: bytes, **meta) -> tuple[int, dict]:
    """A whole tus upload in one PATCH; the final PATCH's status and the upload's state."""
    tus = {"Tus-Resumable": "1.0.0"}
    r = api.post("/uploads", headers={**tus, "Upload-Length": str(len(body)), "Upload-Metadata": tus_metadata(**meta)})
    assert r.status_code == 201, r.text
    loc = tus_url("http://testserver", r.headers["location"])
    r = api.patch(loc, content=body, headers={**tus, "Upload-Offset": "0",
                                              "Content-Type": "application/offset+octet-stream"})
    return r.status_code, api.get(loc).json()


def test_the_tus_location_is_a_path_so_a_client_behind_a_tls_proxy_stays_on_https(api, project):
    # https://e4p.lab terminating TLS in front of the server: built from the request, the Location
    # said http://e4p.lab/..., and the client sent its key there in the clear
    r = api.post("/uploads", headers={"Tus-Resumable": "1.0.0", "Upload-Length": "10", "Host": "e4p.lab",
                                      "X-Forwarded-Proto": "https",
                                      "Upload-Metadata": tus_metadata(project="p", source="pt")})
    assert r.status_code == 201, r.text
    loc = r.headers["location"]
    assert loc.startswith("/api/v1/uploads/") and len(loc.rsplit("/", 1)[1]) == 32, loc


def test_a_umi_zarr_joins_lerobot_data_with_the_pt_task_or_the_one_given(api, tmp_path):
    """LeRobot data carries task_index (the context's last value); a UMI zarr has none. pm takes
    pt's task by default (it is the target task); tm must say which task it shows. A LeRobot file
    of one task is renumbered by the task given, and must be when its number collides."""
    assert api.post("/projects", json={"name": "p", "action_horizon": 5}).status_code == 201
    pt = write_lerobot(make_frames(seed=1), tmp_path / "pt", task_id=2)
    r = upload(api, zip_folder(pt, tmp_path / "pt.zip").read_bytes(), source="pt", name="teleop")
    assert r.status_code == 201 and r.json()["task_index"] is None and r.json()["stats"]["has_task_index"]
    umi = write_zarr(make_frames(seed=2), tmp_path / "umi.zarr.zip").read_bytes()
    r = upload(api, umi, source="pm", name="umi")
    assert r.status_code == 201, r.text
    pm = r.json()
    assert pm["task_index"] == 2 and pm["stats"]["context_dim"] == 3 and pm["stats"]["has_task_index"]
    assert pm["stats"]["context_stats"]["min"][-1] == pm["stats"]["context_stats"]["max"][-1] == 2
    # the same bytes again: the same dataset, with its task or without naming one; another task is refused
    assert upload(api, umi, source="pm", name="umi").json()["id"] == pm["id"]
    again = api.post("/projects/p/datasets", params={"source": "pm", "task_index": 2}, content=umi)
    assert again.status_code == 200 and again.json()["id"] == pm["id"]
    other = api.post("/projects/p/datasets", params={"source": "pm", "task_index": 5}, content=umi)
    assert other.status_code == 422 and f"delete dataset {pm['id']}" in other.json()["detail"]["msg"]
    # another task's zarr must name its task, and then takes it
    plug = write_zarr(make_frames(seed=3), tmp_path / "plug.zarr.zip").read_bytes()
    r = upload(api, plug, source="tm", name="plug")
    assert r.status_code == 422 and "task_index=N" in r.json()["detail"]["msg"]
    r = api.post("/projects/p/datasets", params={"source": "tm", "name": "plug", "task_index": 7}, content=plug)
    assert r.status_code == 201 and r.json()["task_index"] == 7
    # LeRobot numbers every dataset's tasks from 0: another task's dataset arrives with pt's task
    # (here 2), and pm's with another; each is refused with the number to give it, then renumbered
    def lerobot(seed, task, source, **params):
        folder = write_lerobot(make_frames(seed=seed), tmp_path / f"{source}{seed}", task_id=task)
        body = zip_folder(folder, tmp_path / f"{source}{seed}.zip").read_bytes()
        return api.post("/projects/p/datasets", params={"source": source, "name": f"{source}{seed}", **params},
                        content=body)

    r = lerobot(4, 2, "tm")
    assert r.status_code == 422 and "shows task_index 2, the task of the project's pt dataset" in r.json()["detail"]["msg"]
    assert "task_index=8" in r.json()["detail"]["msg"]  # one past every task the project has (7)
    r = lerobot(4, 2, "tm", task_index=8)
    assert r.status_code == 201 and r.json()["task_index"] == 8
    assert r.json()["stats"]["context_stats"]["min"][-1] == r.json()["stats"]["context_stats"]["max"][-1] == 8
    r = lerobot(5, 0, "pm")
    assert r.status_code == 422 and "must show pt's task. Upload it with task_index=2" in r.json()["detail"]["msg"]
    assert lerobot(5, 0, "pm", task_index=2).json()["task_index"] == 2
    r = lerobot(6, 8, "pt")  # and the other way round: pt data showing the tm dataset's task
    assert r.status_code == 422 and "the task of the project's tm dataset" in r.json()["detail"]["msg"]
    two = make_frames(seed=7)
    mixed = write_parquet(two, tmp_path / "mixed.parquet", task_index=np.where(two.episode < 2, 3, 4)).read_bytes()
    r = api.post("/projects/p/datasets", params={"source": "tm", "name": "mixed"}, content=mixed)
    assert r.status_code == 201 and [t["task_index"] for t in r.json()["tasks"]] == [3, 4]  # its own
    assert api.delete(f"/datasets/{r.json()['id']}").status_code == 204
    # a file of two tasks renumbers from the task given: 3 becomes 9, 4 becomes 10
    r = api.post("/projects/p/datasets", params={"source": "tm", "name": "mixed", "task_index": 9}, content=mixed)
    assert r.status_code == 201 and [t["task_index"] for t in r.json()["tasks"]] == [9, 10], r.text
    assert (r.json()["stats"]["context_stats"]["min"][-1], r.json()["stats"]["context_stats"]["max"][-1]) == (9, 10)
    # tus metadata carries it too; a bad one is refused before any byte is sent
    status, state = _tus_upload(api, write_zarr(make_frames(seed=8), tmp_path / "t.zarr.zip").read_bytes(),
                                project="p", source="tm", filename="t.zarr.zip", task_index=7)
    assert status == 204 and state["status"] == "finished" and state["task_index"] == 7
    assert api.get(f"/datasets/{state['dataset_id']}").json()["task_index"] == 7
    r = api.post("/uploads", headers={"Tus-Resumable": "1.0.0", "Upload-Length": "10",
                                      "Upload-Metadata": tus_metadata(project="p", source="tm", task_index=-1)})
    assert r.status_code == 422 and "task_index must be a whole number" in r.json()["detail"]
    assert [d["name"] for d in api.get("/projects/p/datasets").json()] == ["teleop", "umi", "plug", "tm4", "pm5",
                                                                           "mixed", "t.zarr.zip"]
    assert list(api.app_settings.tmp_dir.iterdir()) == []


def test_a_pt_dataset_of_several_lerobot_tasks_keeps_a_tm_dataset_off_each_of_them(api, tmp_path):
    """LeRobot's own v3.0 output with two tasks (0 "insert the peg", 1 "…slowly") as pt: another
    task's LeRobot dataset, numbered 0 as LeRobot numbers every dataset, must not pass as one of
    them (the check once held only where pt showed one task), and renumbered it keeps its name."""
    from ..e4p.test_data import LEROBOT_SAVED

    assert api.post("/projects", json={"name": "p", "action_horizon": 20}).status_code == 201
    pt = zip_folder(LEROBOT_SAVED / "so101-v3.0", tmp_path / "pt.zip").read_bytes()
    r = api.post("/projects/p/datasets", params={"source": "pt", "name": "so101"}, content=pt)
    assert r.status_code == 201, r.text
    assert [(t["task_index"], t["task"]) for t in r.json()["tasks"]] == [(0, "insert the peg"),
                                                                          (1, "insert the peg slowly")]
    assert r.json()["features"]["observation.images.wrist"] == {"dtype": "video", "shape": [8, 8, 3]}
    assert "tasks" not in r.json()["stats"] and r.json()["stats"]["n_tasks"] == 2  # the list once
    frames = make_frames(lengths=[30, 30], d=4, k=4, seed=3)
    tm = zip_folder(write_lerobot(frames, tmp_path / "plug", task="plug the cable", task_id=1), tmp_path / "tm.zip")
    r = api.post("/projects/p/datasets", params={"source": "tm", "name": "plug"}, content=tm.read_bytes())
    assert r.status_code == 422, r.text
    msg = r.json()["detail"]["msg"]
    assert "shows task_index 1, the task of the project's pt dataset 1" in msg and "task_index=2" in msg, msg
    r = api.post("/projects/p/datasets", params={"source": "tm", "name": "plug", "task_index": 2},
                 content=tm.read_bytes())
    assert r.status_code == 201 and r.json()["tasks"] == [{"task_index": 2, "task": "plug the cable", "episodes": 2}]
    # another dataset of other tasks, numbered 0 and 1 as LeRobot numbers them: renumbered from 3
    two_tasks = make_frames(lengths=[30, 30], d=4, k=4, seed=4)
    others = write_parquet(two_tasks, tmp_path / "others.parquet", task_index=two_tasks.episode).read_bytes()
    r = api.post("/projects/p/datasets", params={"source": "tm", "name": "others"}, content=others)
    assert r.status_code == 422 and "shows task_index [0, 1], the tasks of the project's pt dataset 1" in r.text
    assert "Upload it with task_index=3" in r.text and "to renumber its tasks from there" in r.text, r.text
    r = api.post("/projects/p/datasets", params={"source": "tm", "name": "others", "task_index": 3}, content=others)
    assert r.status_code == 201 and [t["task_index"] for t in r.json()["tasks"]] == [3, 4], r.text
    # a pm file of both pt tasks is pt's task; one of another task is not, and one of several cannot be renumbered
    # (other recordings each: the same frames again would be refused as such, whatever their tasks)
    frames = make_frames(lengths=[30, 30], d=4, k=4, seed=5)
    both = write_parquet(frames, tmp_path / "both.parquet", task_index=np.where(frames.episode < 1, 0, 1))
    assert api.post("/projects/p/datasets", params={"source": "pm"}, content=both.read_bytes()).status_code == 201
    other = write_parquet(frames, tmp_path / "other.parquet", task_index=np.where(frames.episode < 1, 0, 5))
    r = api.post("/projects/p/datasets", params={"source": "pm"}, content=other.read_bytes())
    assert r.status_code == 422 and "shows task_index [0, 5] but the project's pt data shows [0, 1]" in r.text, r.text
    assert "Renumber its task_index column to pt's tasks" in r.text  # no renumbering from one number fits
    frames = make_frames(lengths=[30, 30], d=4, k=4, seed=6)
    moved = write_parquet(frames, tmp_path / "moved.parquet", task_index=np.where(frames.episode < 1, 5, 6))
    r = api.post("/projects/p/datasets", params={"source": "pm"}, content=moved.read_bytes())
    assert r.status_code == 422 and "Upload it with task_index=0" in r.text and "its tasks from there" in r.text
    r = api.post("/projects/p/datasets", params={"source": "pm", "task_index": 0}, content=moved.read_bytes())
    assert r.status_code == 201 and [t["task_index"] for t in r.json()["tasks"]] == [0, 1], r.text


@pytest.fixture
def small_disk(tmp_path):
    """A 16 MiB file system for the data folder (tmpfs; needs root, as CI and this machine's sessions are)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(disk)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here (not root)")
    yield disk
    subprocess.run(["umount", "-l", str(disk)], check=True)


def test_an_upload_that_fills_the_disk_is_a_507_and_leaves_nothing(small_disk, tmp_path):
    svc = Service(small_disk / "var")
    try:
        svc.start_server(workers=0)
        with svc.client() as c:
            assert c.post("/projects", json={"name": "p", "action_horizon": 5}).status_code == 201
            big = write_parquet(make_frames(n_episodes=30, length=10_000, d=14, k=1), tmp_path / "big.parquet")
            assert big.stat().st_size > 20 << 20  # random floats do not compress: more than the disk holds
            r = c.post("/projects/p/datasets", params={"source": "pt"}, content=big.read_bytes())
            assert r.status_code == 507, r.text
            assert "disk is full" in r.json()["detail"] and "nothing of this request was kept" in r.json()["detail"]
            assert list((small_disk / "var" / "tmp").iterdir()) == []  # the partial file went with it
            assert c.get("/projects/p/datasets").json() == []
            # an archive that fits, but not twice: the disk fills as it is unpacked, which is not the
            # archive's fault (it read as "archive entry … is truncated", a 422)
            folder = write_lerobot(make_frames(n_episodes=14, length=10_000, d=14, k=1), tmp_path / "ds")
            with tarfile.open(tmp_path / "ds.tar", "w") as t:
                t.add(folder, arcname="ds")
            assert 9 << 20 < (tmp_path / "ds.tar").stat().st_size < 12 << 20
            r = c.post("/projects/p/datasets", params={"source": "pt"}, content=(tmp_path / "ds.tar").read_bytes())
            assert r.status_code == 507 and "disk is full" in r.json()["detail"], r.text
            assert list((small_disk / "var" / "tmp").iterdir()) == []  # nor its unpacked half
            # the server goes on, and the space is free again for an upload that fits
            r = c.post("/projects/p/datasets", params={"source": "pt"},
                       content=write_parquet(make_frames(), tmp_path / "small.parquet").read_bytes())
            assert r.status_code == 201, r.text
        # resumably, as e4p upload sends it: every chunk that no longer fits is a 507; the client gives
        # up after its retries (it used to PATCH again at once, forever) saying why, resumable later
        with Client(svc.url, ADMIN, state_dir=tmp_path / "state", retries=2, backoff=0.1) as station:
            t0 = time.monotonic()
            with pytest.raises(E4PError) as e:
                station.upload(big, "p", "pt", chunk_size=2 << 20)
            assert time.monotonic() - t0 < 30
        assert e.value.status == 507 and "disk is full" in str(e.value) and "upload again resumes" in str(e.value)
        (part,) = (small_disk / "var" / "uploads").glob("*.part")
        assert part.stat().st_size % (2 << 20) == 0  # whole chunks only: the one that failed was dropped
        log = (small_disk / f"server-{svc.port}.log").read_text().splitlines()
        patches = [line for line in log if '"disk_full"' in line and '"/api/v1/uploads/' in line]
        assert len(patches) == 3  # the PATCH and its two retries, backing off between them
    finally:
        svc.close()


def test_the_task_checks_take_a_dataset_of_more_tasks_than_it_lists_as_unknown():
    from app.ingest import task_set

    listed = [{"task_index": i, "task": None, "episodes": 1} for i in range(3)]
    assert task_set({"has_task_index": True, "tasks": listed, "n_tasks": 3}) == {0, 1, 2}
    assert task_set({"has_task_index": True, "tasks": listed, "n_tasks": 1200}) is None
    assert task_set({"has_task_index": False}) == set()
    # described before tasks were listed: the context's last value, where it holds one task
    old = {"has_task_index": True, "context_stats": {"min": [0.5, 3.0], "max": [2.0, 3.0]}}
    assert task_set(old) == {3}
    assert task_set({**old, "context_stats": {"min": [0.5, 3.0], "max": [2.0, 4.0]}}) is None


def test_an_uploads_hash_follows_its_writes_and_stops_when_cancelled(tmp_path):
    from app.storage import Hashing

    body = np.random.default_rng(0).bytes(3 * Hashing._BLOCK + 12345)
    path = tmp_path / "body.part"
    with open(path, "wb") as f:
        following = Hashing(path, following=True)
        for i in range(0, len(body), 700_001):  # pieces that straddle its read blocks
            f.write(body[i:i + 700_001])
            f.flush()
            following.wrote(len(body[i:i + 700_001]))
        time.sleep(0.05)
        assert not following.done()  # caught up, and waiting for more until told the file is complete
        following.finish()
    assert following.result() == hashlib.sha256(body).hexdigest()
    assert Hashing(path).result() == hashlib.sha256(body).hexdigest()  # a file already whole
    with open(path, "ab") as f:
        waiting = Hashing(path, following=True)
        waiting.wrote(len(body))
        waiting.cancel()
    with pytest.raises(OSError, match="cancelled"):
        waiting.result()


def test_a_duplicates_validating_read_stops_once_its_digest_shows_it(api, project, tmp_path, monkeypatch):
    """A digest still being computed when the read starts: once it shows bytes already stored, the
    read stops at its next batch, and the answer is the dataset they are."""
    from sqlalchemy import select

    import app.ingest
    from app.db import get_database
    from app.models import Project
    from app.storage import Hashing

    body = write_parquet(make_frames(), tmp_path / "a.parquet", row_group_size=30).read_bytes()  # 4 batches
    first = upload(api, body).json()
    settings = api.app_settings
    db = get_database(settings.db_url)
    with db.read() as s:
        proj = s.scalars(select(Project).where(Project.name == first["project"])).one()
    temp = settings.tmp_dir / "again.part"
    temp.write_bytes(body)
    digest = Hashing(temp, following=True)
    digest.wrote(len(body))  # every byte on disk, the digest not yet final
    asked, real_scan = [], app.ingest.scan

    def scan(*args, stop, **kw):
        def asking():
            asked.append(1)
            if len(asked) == 1:
                digest.finish()  # the digest completes as the read reaches its first batch
                digest.result()
            return stop()
        return real_scan(*args, stop=asking, **kw)

    monkeypatch.setattr(app.ingest, "scan", scan)
    got = app.ingest.ingest(db, settings, proj, "pt", "again", temp, digest, len(body), None)
    assert not got.created and got.dataset.id == first["id"]
    assert asked == [1]  # stopped at the first of its four batches
    blob = settings.blobs_dir / "sha256" / first["sha256"][:2] / first["sha256"]
    assert not temp.exists() and stored(api)[:2] == (1, [blob])


def _episodes(frames: Frames, keep) -> Frames:
    rows = np.isin(frames.episode, keep)
    return Frames(frames.actions[rows], frames.context[rows], frames.episode[rows], frames.frame_index[rows])


def test_recordings_already_stored_in_other_bytes_are_refused_naming_the_dataset_that_holds_them(api, project,
                                                                                                 tmp_path):
    """A session's folder, then the week's collection holding it, or a stored LeRobot folder's Parquet
    export: new bytes, stored frames. Each is a 409 naming the dataset and episodes, and keeps nothing."""
    week = make_frames(n_episodes=6, length=20, seed=21)

    def exported(frames, name):  # a LeRobot Parquet export, with its task_index column
        return write_parquet(frames, tmp_path / name, task_index=np.zeros(len(frames.episode), int)).read_bytes()

    day1 = exported(_episodes(week, [0, 1, 2, 3]), "day1.parquet")
    first = upload(api, day1, name="day1")
    assert first.status_code == 201, first.text
    assert stored(api)[0] == 1 and len(stored(api)[1]) == 1
    as_lerobot = zip_folder(write_lerobot(_episodes(week, [0, 1, 2, 3]), tmp_path / "day1-lerobot"),
                            tmp_path / "day1-lerobot.zip").read_bytes()
    r = upload(api, as_lerobot, name="day1 again")
    assert r.status_code == 409, r.text
    msg = r.json()["detail"]["msg"]
    assert msg.startswith("4 of this file's 4 episodes are recordings the project already holds"), msg
    assert "pt dataset 1 ('day1': this file's 0–3 are its 0–3)" in msg, msg
    assert "to replace what it holds with this file, delete dataset 1 first" in msg, msg
    assert r.json()["detail"]["column"] == "episode_index"
    whole = write_lerobot(week, tmp_path / "week", version="v2.1")
    r = upload(api, zip_folder(whole, tmp_path / "week.zip").read_bytes(), name="week")
    assert r.status_code == 409 and "4 of this file's 6 episodes" in r.json()["detail"]["msg"], r.text
    assert "upload the other 2 (this file's 4–5) alone, or delete dataset 1 first" in r.json()["detail"]["msg"]
    # whatever the source or task it is sent as, and over tus as well
    r = api.post("/projects/p/datasets", params={"source": "pm", "task_index": 0}, content=as_lerobot)
    assert r.status_code == 409 and "in pt dataset 1 ('day1'" in r.json()["detail"]["msg"], r.text
    status, state = _tus_upload(api, as_lerobot, project="p", source="tm", filename="d.zip", task_index=4)
    # (a 422 there: to a tus client a 409 says its offset was wrong, to be asked and sent again)
    assert status == 422 and state["status"] == "failed" and "pt dataset 1" in state["error"]["msg"], state
    assert stored(api) == (1, stored(api)[1], [])  # nothing of any of them kept
    assert len(stored(api)[1]) == 1
    # the rest of the week goes up alone; and once day1 is deleted, its frames are new again
    assert upload(api, exported(_episodes(week, [4, 5]), "rest.parquet"), name="rest").status_code == 201
    assert api.delete("/datasets/1").status_code == 204
    r = upload(api, as_lerobot, name="day1 as LeRobot")
    assert r.status_code == 201 and r.json()["n_episodes"] == 4, r.text


def test_the_same_recordings_in_two_files_at_once_are_kept_once(served, tmp_path):
    """Two stations sending one session in different packagings at the same moment: on PostgreSQL
    the two uploads hold different blob locks, so the project's episode lock is what keeps the
    second from checking its prints before the first has recorded them."""
    with served.client() as c:
        assert c.post("/projects", json={"name": "p", "action_horizon": 5, "auto_diagnose": False}).status_code == 201
        for i in range(15):
            frames = make_frames(n_episodes=20, length=100, seed=100 + i)
            bodies = [write_parquet(frames, tmp_path / f"{i}-{g}.parquet", row_group_size=g).read_bytes()
                      for g in (500, 65536)]
            with served.client() as c1, served.client() as c2, ThreadPoolExecutor(2) as pool:
                sent = [pool.submit(cl.post, "/projects/p/datasets", params={"source": "pt", "name": f"{i}"},
                                    content=body) for cl, body in zip((c1, c2), bodies)]
                statuses = sorted(f.result().status_code for f in sent)
            assert statuses == [201, 409], [f.result().text for f in sent]
        assert len(c.get("/projects/p/datasets").json()) == 15
