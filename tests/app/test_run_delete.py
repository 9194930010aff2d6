"""Deleting a run: its row, curve, checkpoint and folder go; a job that still needs it keeps it."""

import os
import subprocess
import sys

from e4p.data import write_parquet

from ..helpers import ADMIN, ROOT, Service, gaussian_frames, postgres_service, wait_job


def test_a_run_goes_with_its_checkpoint_and_folder_unless_a_job_still_needs_it(service, tmp_path):
    _delete_runs(service, tmp_path)


def test_deleting_a_run_on_postgres(tmp_path):
    with postgres_service(tmp_path) as svc:
        _delete_runs(svc, tmp_path)


def _delete_runs(service: Service, tmp_path):
    service.start_server(workers=0)
    with service.client() as c:
        assert c.post("/projects", json={"name": "p", "action_horizon": 2, "auto_diagnose": False}).status_code == 201
        body = write_parquet(gaussian_frames(6, 20, 2, 1.0, 1), tmp_path / "pt.parquet").read_bytes()
        assert c.post("/projects/p/datasets", params={"source": "pt"}, content=body).status_code == 201
        # two seeds: the same training twice can write the same checkpoint bytes, one blob that both
        # runs hold (content-addressed), which the first run's deletion then rightly keeps
        jobs = [c.post("/projects/p/jobs", json={"kind": "train", "params": {
            "admission": "native", "steps": 20, "seed": seed}}).json()["id"] for seed in (0, 1)]
        worker = service.start_worker()
        runs = [wait_job(c, j, timeout=120)["result"]["run_id"] for j in jobs]
        worker.stop()
        run = c.get(f"/runs/{runs[0]}").json()
        blob = service.data_dir / "blobs" / "sha256" / run["checkpoint_sha256"][:2] / run["checkpoint_sha256"]
        folder = service.data_dir / "runs" / str(runs[0])
        assert blob.exists() and folder.is_dir() and c.get(f"/runs/{runs[0]}/metrics").json()["step"]
        assert c.get(f"/runs/{runs[1]}").json()["checkpoint_sha256"] != run["checkpoint_sha256"]

        reader = c.post("/keys", json={"name": "viewer", "scopes": ["read"], "projects": ["p"]}).json()["key"]
        r = c.delete(f"/runs/{runs[0]}", headers={"Authorization": f"Bearer {reader}"})
        assert r.status_code == 403 and c.get(f"/runs/{runs[0]}").status_code == 200
        # an evaluation queued on it (no worker to run it): the run must stay until it is done or cancelled
        ev = c.post("/projects/p/jobs", json={"kind": "evaluate", "params": {"run_id": runs[0]}}).json()["id"]
        r = c.delete(f"/runs/{runs[0]}")
        assert r.status_code == 409 and f"job(s) {ev}" in r.json()["detail"] and "cancel" in r.json()["detail"]
        assert blob.exists() and c.get(f"/runs/{runs[0]}").status_code == 200
        assert c.post(f"/jobs/{ev}/cancel").status_code == 200

        assert c.delete(f"/runs/{runs[0]}").status_code == 204
        assert c.get(f"/runs/{runs[0]}").status_code == 404 and c.get(f"/runs/{runs[0]}/metrics").status_code == 404
        assert not blob.exists() and not folder.exists()
        assert [r["id"] for r in c.get("/runs", params={"project": "p"}).json()] == [runs[1]]  # the other stays
        assert c.get(f"/runs/{runs[1]}/checkpoint").status_code == 200
        assert c.delete(f"/runs/{runs[0]}").status_code == 404

    # from the command line, as an admin at a station would
    env = {**os.environ, "E4P_URL": service.url, "E4P_API_KEY": ADMIN, "PYTHONPATH": str(ROOT)}
    cli = [sys.executable, "-m", "app.cli", "runs", "delete", str(runs[1])]
    r = subprocess.run(cli, env=env, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "Aborted" in r.stderr  # no terminal to say yes: nothing deleted
    r = subprocess.run(cli + ["--yes"], env=env, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and f"deleted run {runs[1]} of project 'p'" in r.stdout, r.stderr
    with service.client() as c:
        assert c.get("/runs", params={"project": "p"}).json() == []
