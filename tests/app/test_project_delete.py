"""Deleting a project: everything of it goes, rows and files, and nothing of another project."""

import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import pytest

from e4p.data import write_parquet

from ..helpers import ADMIN, ROOT, Service, gaussian_frames, postgres_service, tus_metadata, tus_url, wait_job


def _upload(c, project, source, path):
    r = c.post(f"/projects/{project}/datasets", params={"source": source}, content=path.read_bytes())
    assert r.status_code == 201, r.text
    return r.json()


def _delete_a_project_with_everything_in_it(svc: Service, tmp_path):
    svc.start_server(workers=0)
    settings_dir = svc.data_dir
    with svc.client() as c:
        for name in ("a", "b"):
            assert c.post("/projects", json={"name": name, "action_horizon": 2, "auto_diagnose": False}).status_code == 201
        shared = write_parquet(gaussian_frames(6, 20, 2, 1.0, 1), tmp_path / "pt.parquet")
        pt_a, pt_b = _upload(c, "a", "pt", shared), _upload(c, "b", "pt", shared)  # one blob, two projects
        pm_a = _upload(c, "a", "pm", write_parquet(gaussian_frames(6, 20, 2, 2.0, 2), tmp_path / "pm.parquet"))
        r = c.post("/uploads", headers={"Tus-Resumable": "1.0.0", "Upload-Length": "1000",
                                        "Upload-Metadata": tus_metadata(project="a", source="pm")})
        part = settings_dir / "uploads" / f"{tus_url(svc.url, r.headers['location']).rsplit('/', 1)[1]}.part"
        assert part.exists()
        train = c.post("/projects/a/jobs", json={"kind": "train", "params": {"admission": "native", "steps": 20}})
        worker = svc.start_worker()
        run_id = wait_job(c, train.json()["id"], timeout=120)["result"]["run_id"]
        worker.stop()
        checkpoint = c.get(f"/runs/{run_id}").json()["checkpoint_sha256"]
        blob = settings_dir / "blobs" / "sha256"
        assert (blob / checkpoint[:2] / checkpoint).exists() and (settings_dir / "runs" / str(run_id)).exists()

        queued = c.post("/projects/a/jobs", json={"kind": "describe", "params": {"dataset_id": pm_a["id"]}}).json()
        r = c.delete("/projects/a")
        assert r.status_code == 409 and f"jobs queued or running ({queued['id']}): cancel them first" in r.text
        assert c.get("/projects/a").status_code == 200  # nothing of it went
        c.post(f"/jobs/{queued['id']}/cancel")
        station = c.post("/keys", json={"name": "st", "scopes": ["upload", "read"], "projects": ["a"]}).json()["key"]
        r = c.delete("/projects/a", headers={"Authorization": f"Bearer {station}"})
        assert r.status_code == 403  # an admin's call

        # the command line asks first, and a "no" deletes nothing
        env = {**os.environ, "E4P_URL": svc.url, "E4P_API_KEY": ADMIN, "PYTHONPATH": str(ROOT)}
        cli = [sys.executable, "-m", "app.cli", "projects", "delete", "a"]
        r = subprocess.run(cli, env=env, input="n\n", capture_output=True, text=True, cwd=ROOT, timeout=60)
        assert r.returncode == 1 and "delete project 'a' with its 2 dataset(s)" in r.stdout, r.stdout + r.stderr
        assert c.get("/projects/a").status_code == 200
        r = subprocess.run(cli + ["--yes"], env=env, capture_output=True, text=True, cwd=ROOT, timeout=60)
        assert r.returncode == 0 and "deleted project 'a'" in r.stdout, r.stderr

        assert c.get("/projects/a").status_code == 404
        assert [p["name"] for p in c.get("/projects").json()] == ["b"]
        for gone in (f"/datasets/{pt_a['id']}", f"/datasets/{pm_a['id']}", f"/runs/{run_id}",
                     f"/jobs/{train.json()['id']}", f"/jobs/{queued['id']}"):
            assert c.get(gone).status_code == 404, gone
        assert not (blob / pm_a["sha256"][:2] / pm_a["sha256"]).exists()
        assert not (blob / checkpoint[:2] / checkpoint).exists()
        assert not part.exists() and not (settings_dir / "runs" / str(run_id)).exists()
        # project b keeps its dataset and the bytes it shared with a
        assert c.get(f"/datasets/{pt_b['id']}").json()["sha256"] == pt_a["sha256"]
        assert (blob / pt_b["sha256"][:2] / pt_b["sha256"]).exists()
        r = subprocess.run(cli[:-1] + ["nope", "--yes"], env=env, capture_output=True, text=True, cwd=ROOT, timeout=60)
        assert r.returncode == 1 and "no project named 'nope'" in r.stderr
        # the station's key lost the project: one created again under its name is not the station's
        assert [k["projects"] for k in c.get("/keys").json() if k["name"] == "st"] == [[]]
        assert c.post("/projects", json={"name": "a", "action_horizon": 2}).status_code == 201
        assert c.get("/projects/a", headers={"Authorization": f"Bearer {station}"}).status_code == 403


def test_deleting_a_project_removes_its_rows_and_files_and_keeps_what_others_share(service, tmp_path):
    _delete_a_project_with_everything_in_it(service, tmp_path)


def test_deleting_a_project_on_postgres(tmp_path):
    with postgres_service(tmp_path) as svc:
        _delete_a_project_with_everything_in_it(svc, tmp_path)


@pytest.mark.parametrize("database", ["sqlite", "postgres"])
def test_an_upload_racing_its_projects_delete_is_kept_whole_or_not_at_all(tmp_path, database):
    """The delete either sees the upload's dataset (and removes it with its blob) or the upload
    finds its project gone (404). Before, the upload's row failed its foreign key: a 500 and
    an orphaned blob."""
    with (postgres_service(tmp_path) if database == "postgres" else _sqlite(tmp_path)) as svc:
        svc.start_server(workers=0)
        blobs = svc.data_dir / "blobs" / "sha256"
        outcomes = set()
        with svc.client() as c:
            for i in range(20):
                assert c.post("/projects", json={"name": "r", "action_horizon": 2}).status_code == 201
                body = write_parquet(gaussian_frames(40, 50, 2, 1.0, i), tmp_path / f"{i}.parquet").read_bytes()
                with svc.client() as c1, svc.client() as c2, ThreadPoolExecutor(2) as pool:
                    up = pool.submit(c1.post, "/projects/r/datasets", params={"source": "pt"}, content=body)
                    time.sleep(0.01 * (i % 5))  # the delete lands before, during and after the validation
                    gone = pool.submit(c2.delete, "/projects/r")
                    up, gone = up.result(), gone.result()
                if gone.status_code == 409:  # the upload's auto-diagnosis was queued first
                    [job] = [j["id"] for j in c.get("/jobs", params={"project": "r", "status": "queued"}).json()]
                    c.post(f"/jobs/{job}/cancel")
                    gone = c.delete("/projects/r")
                assert up.status_code in (201, 404) and gone.status_code == 204, (up.text, gone.text)
                outcomes.add(up.status_code)
                assert c.get("/projects/r").status_code == 404
                assert [p for p in blobs.glob("*/*")] == []  # nothing orphaned, whichever came first
        assert 201 in outcomes  # the race went both ways at least once (404: the project was gone first)


@contextmanager
def _sqlite(tmp_path):
    svc = Service(tmp_path / "var")
    try:
        yield svc
    finally:
        svc.close()
