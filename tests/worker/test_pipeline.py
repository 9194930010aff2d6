"""The ε4P pipeline through the real server and worker: upload → auto diagnose → train → evaluate."""

import hashlib
import os
import signal
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from e4p.data import Keys, read_chunks, write_parquet
from e4p.policy import FlowPolicy
from e4p.train import action_error
from worker.training import split_validation

from ..e4p.test_separability import GRID_FINE, exact_auc_variance, exact_t_pm
from ..helpers import ADMIN, gaussian_frames, processes_with, running, wait_job, wait_until


def _upload(c, tmp_path, source, scale, seed, n_episodes=100, length=40):
    body = write_parquet(gaussian_frames(n_episodes, length, 2, scale, seed), tmp_path / f"{source}.parquet")
    r = c.post("/projects/p/datasets", params={"source": source, "name": f"{source}-gauss"},
               content=body.read_bytes())
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _pt_only_project(c, tmp_path) -> None:
    """Project p with one small pt dataset and no auto-diagnosis: a training run's minimum."""
    assert c.post("/projects", json={"name": "p", "action_horizon": 2, "auto_diagnose": False}).status_code == 201
    _upload(c, tmp_path, "pt", 1.0, seed=1, n_episodes=20)


def _train_past(c, step: int, timeout: float, **params) -> tuple[int, dict]:
    """Queue a native train job in project p; return its id and its run once the run has passed `step`."""
    jid = c.post("/projects/p/jobs", json={"kind": "train", "params": {
        "admission": "native", "batch_size": 64, **params}}).json()["id"]
    runs = wait_until(lambda: [x for x in c.get("/runs", params={"project": "p"}).json() if x["step"] >= step],
                      timeout, f"training to pass step {step}")
    return jid, runs[0]


def test_auto_diagnosed_t_pm_matches_closed_form_and_e4p_training_honours_it(service, tmp_path):
    service.start_server(workers=1)
    with service.client() as c:
        assert c.post("/projects", json={"name": "p", "action_horizon": 2}).status_code == 201
        _upload(c, tmp_path, "pt", 0.5, seed=1)
        _upload(c, tmp_path, "pm", 1.0, seed=2)
        queued = c.get("/jobs", params={"project": "p"}).json()
        assert sorted(j["kind"] for j in queued) == ["diagnose_pm", "diagnose_tm"]  # coalesced: one of each
        b = wait_until(lambda: c.get("/projects/p/boundaries").json()["t_pm"], 300, "t_pm")
        exact = exact_t_pm(exact_auc_variance(GRID_FINE, 2.0, 4))  # chunks of H=2 x d=2: D = 4, r = 2
        assert abs(b["value"] - exact) < 0.05, (b, exact)
        assert b["ci_low"] <= b["value"] <= b["ci_high"] and b["sigma"] == 0.05
        assert b["dataset_ids"] == {"pt": [1], "pm": [2]}
        curve = c.get("/projects/p/curves", params={"kind": "auc"}).json()
        assert len(curve["t"]) == 24 and len(curve["ci_low"]) == 24 and curve["auc"][0] > 0.8
        job = c.get(f"/jobs/{b['job_id']}").json()
        assert job["status"] == "succeeded" and job["result"]["t_pm"] == b["value"]

        r = c.post("/projects/p/jobs", json={"kind": "train", "params": {
            "admission": "e4p", "sources": ["pt", "pm"], "steps": 300, "batch_size": 128, "log_every": 25}})
        assert r.status_code == 202, r.text
        assert r.json()["params"]["windows"]["pm"] == [b["value"], 1.0]
        job = wait_job(c, r.json()["id"], timeout=300)
        assert job["status"] == "succeeded", job
        run = c.get(f"/runs/{job['result']['run_id']}").json()
        assert run["windows"]["pm"] == [b["value"], 1.0] and run["boundary_ids"] == {"t_pm": b["id"]}
        lo, hi = run["t_ranges"]["pm"]
        assert b["value"] <= lo and hi <= 1.0  # pm drawn only from [t_pm, 1]
        hist = np.array(run["t_histograms"]["pm"])
        bins = len(hist)
        assert hist[: int(np.floor(b["value"] * bins))].sum() == 0 and hist.sum() > 0
        assert run["t_ranges"]["pt"][0] < 0.05
        metrics = c.get(f"/runs/{run['id']}/metrics").json()
        assert metrics["step"] == list(range(25, 301, 25))
        ck = httpx.get(f"{service.url}/api/v1/runs/{run['id']}/checkpoint", headers={"Authorization": f"Bearer {ADMIN}"})
        assert ck.status_code == 200 and hashlib.sha256(ck.content).hexdigest() == run["checkpoint_sha256"]

        ev = wait_job(c, c.post("/projects/p/jobs", json={"kind": "evaluate",
                                                           "params": {"run_id": run["id"]}}).json()["id"])
        assert ev["status"] == "succeeded" and ev["result"]["action_mse"] > 0
        # by default, the pt episodes the run held out (10 of 100, its val_fraction): the figure recomputed
        # here from the uploaded file, the downloaded policy and the training's own split
        assert ev["result"]["held_out"] is True and ev["result"]["n_episodes"] == 10
        # what every job list shows of it: which run, the figure, and on what (and of the train job, its run)
        assert job["message"].startswith(f"run {run['id']}: step 300/300, loss "), job["message"]
        assert ev["message"] == (f"run {run['id']}: action MSE {ev['result']['action_mse']:.4f} on 10 held-out pt "
                                 "episodes")
        (tmp_path / "run.safetensors").write_bytes(ck.content)
        pt = read_chunks([tmp_path / "pt.parquet"], Keys(), 2)
        trained, held = split_validation(pt, run["config"]["val_fraction"], run["config"]["seed"])
        assert len(set(held.episode.tolist())) == 10 and not set(held.episode.tolist()) & set(trained.episode.tolist())
        mine = action_error(FlowPolicy.load(tmp_path / "run.safetensors"), held, steps=10, seed=0, n=1024)
        assert ev["result"]["action_mse"] == pytest.approx(mine["action_mse"], rel=1e-5)
        table = c.get("/projects/p/runs/compare", params={"ids": str(run["id"])}).json()
        assert table["runs"][0]["action_mse"] == ev["result"]["action_mse"]
        assert table["runs"][0]["windows"]["pm"] == [b["value"], 1.0]
        everything = wait_job(c, c.post("/projects/p/jobs", json={"kind": "evaluate", "params": {
            "run_id": run["id"], "dataset_ids": [1]}}).json()["id"])
        assert everything["result"]["held_out"] is False and everything["result"]["n_episodes"] == 100
        # dataset 1 is the one the run trained on (90 of its episodes): said, where it read as a score on new data
        assert everything["result"]["trained_on"] == [1] and everything["result"]["steps"] == 10
        assert everything["message"].endswith(" on pt datasets [1] (100 episodes, which it trained on)"), \
            everything["message"]
        (said,) = c.get("/projects/p/runs/compare", params={"ids": str(run["id"])}).json()["warnings"]
        assert said.startswith(f"run {run['id']}'s action error was scored on pt datasets it trained on ([1])"), said

        # the queued diagnose_tm trained a pt-only probe policy and found t_tm
        t_tm = wait_until(lambda: c.get("/projects/p/boundaries").json()["t_tm"], 300, "t_tm")
        assert 0.0 <= t_tm["value"] <= 1.0 and t_tm["run_id"] is not None
        probe = c.get(f"/runs/{t_tm['run_id']}").json()
        assert probe["purpose"] == "probe" and probe["windows"] == {"pt": [0.0, 1.0]}
        rel = c.get("/projects/p/curves", params={"kind": "reliance"}).json()
        assert len(rel["d_act"]) == 24 and rel["d_act"][0] == pytest.approx(1.0, abs=1e-6)

        # everything above, and a closed-loop evaluation and the snippets, checked and served without torch
        # in the API's process: a train job's windows were checked with e4p.admission, which imports it, so
        # the first one took 2.5 s to queue, holding SQLite's write lock, and grew the API from 176 to 412 MB
        sim = c.post("/projects/p/jobs", json={"kind": "evaluate", "params": {"run_id": run["id"],
                                                                             "simulator": "insert"}})
        # p's policy maps 2 context values to 2-D actions: not the task's
        assert sim.status_code == 422 and "the simulator needs a policy trained on simulator data" in sim.text
        for fmt in ("json", "lerobot", "openpi"):
            assert c.get("/projects/p/admission", params={"format": fmt}).status_code == 200
        maps = Path(f"/proc/{service.server.p.pid}/maps")
        if maps.exists():
            assert "libtorch" not in maps.read_text(), "the API process loaded torch"


def test_a_job_whose_dataset_was_deleted_while_it_was_queued_fails_once_saying_so(service, tmp_path):
    # a train or evaluate job names its datasets when queued; one deleted before a worker took the
    # job failed on None's sha256, an AttributeError retried to the last attempt
    service.start_server(workers=0)
    with service.client() as c:
        _pt_only_project(c, tmp_path)
        extra = _upload(c, tmp_path, "pt", 1.0, seed=2, n_episodes=20)
        jid = c.post("/projects/p/jobs", json={"kind": "train", "params": {"admission": "native", "steps": 10}}).json()["id"]
        assert c.delete(f"/datasets/{extra}").status_code == 204
        worker = service.start_worker()
        job = wait_job(c, jid, timeout=60)
        assert (job["status"], job["attempts"]) == ("failed", 1), job
        assert job["message"] == (f"dataset(s) [{extra}] were deleted after the job was queued: queue it again "
                                  "(its datasets are chosen when it is queued)")
        logged = wait_until(lambda: [e for e in worker.events("job") if e["job_id"] == jid], 10,
                            "the failed job's log line")  # which says why, as its message does
        assert logged[0]["outcome"] == "failed" and logged[0]["error"] == job["message"] and logged[0]["seconds"] > 0


def test_killed_training_resumes_from_its_checkpoint_with_one_curve(service, tmp_path):
    service.start_server(workers=0)
    with service.client() as c:
        _pt_only_project(c, tmp_path)
        first = service.start_worker()
        jid, _ = _train_past(c, 1200, 120, steps=4000, log_every=50, checkpoint_every=250)
        first.kill()
        service.start_worker()
        job = wait_job(c, jid, timeout=300)
        assert job["status"] == "succeeded" and job["attempts"] == 2
        run = c.get(f"/runs/{job['result']['run_id']}").json()
        metrics = c.get(f"/runs/{run['id']}/metrics", params={"limit": 10000}).json()
        assert metrics["step"] == list(range(50, 4001, 50))  # no gap, no duplicate
        assert len(c.get("/runs", params={"project": "p"}).json()) == 1


def test_train_job_with_torchrun_two_processes(service, tmp_path):
    service.start_server(workers=1)
    with service.client() as c:
        _pt_only_project(c, tmp_path)
        r = c.post("/projects/p/jobs", json={"kind": "train", "params": {
            "admission": "native", "steps": 120, "batch_size": 64, "log_every": 20, "nproc": 2}})
        job = wait_job(c, r.json()["id"], timeout=300)
        assert job["status"] == "succeeded", job
        run = c.get(f"/runs/{job['result']['run_id']}").json()
        assert sum(run["t_histograms"]["pt"]) == 120 * 64  # both ranks' halves of every global batch
        assert c.get(f"/runs/{run['id']}/metrics").json()["step"] == list(range(20, 121, 20))


def test_a_killed_job_process_stops_its_torchrun_and_the_retry_resumes_alone(service, tmp_path):
    service.start_server(workers=0)
    with service.client() as c:
        _pt_only_project(c, tmp_path)
        w = service.start_worker()
        jid, _ = _train_past(c, 300, 180, steps=2000, log_every=50, checkpoint_every=250, nproc=2)
        [child] = w.job_pids()
        torchrun = processes_with("worker.ddp_train", str(service.data_dir))
        assert len(torchrun) == 3, torchrun  # the launcher and its two ranks
        os.kill(child, signal.SIGKILL)  # the job process alone: its torchrun and ranks live on
        # the ranks see their owner gone and stop, long before 2000 steps, and the launcher with them
        wait_until(lambda: not any(map(running, torchrun)), 15, "the orphaned torchrun to stop")
        job = wait_job(c, jid, timeout=300)
        assert job["status"] == "succeeded" and job["attempts"] == 2, job
        metrics = c.get(f"/runs/{job['result']['run_id']}/metrics", params={"limit": 10000}).json()
        assert metrics["step"] == list(range(50, 2001, 50))  # one attempt at a time: no gap, no duplicate
        assert sum(c.get(f"/runs/{job['result']['run_id']}").json()["t_histograms"]["pt"]) == 2000 * 64


def test_cancel_stops_training_and_keeps_the_last_weights(service, tmp_path):
    service.start_server(workers=1)
    with service.client() as c:
        _pt_only_project(c, tmp_path)
        jid, run = _train_past(c, 100, 60, steps=100000)
        t0 = time.time()
        c.post(f"/jobs/{jid}/cancel")
        job = wait_job(c, jid, timeout=30)
        assert job["status"] == "cancelled" and time.time() - t0 < 10
        run = c.get(f"/runs/{run['id']}").json()
        assert run["status"] == "stopped" and run["checkpoint_sha256"] and 0 < run["step"] < 100000


@pytest.mark.parametrize("nproc", [1, 2])
def test_a_diverging_run_fails_once_with_the_reason_and_its_run_is_failed(service, tmp_path, nproc):
    """pm recorded at 1e20 pt's scale overflows the loss. The NaN loss could not be stored (run_metrics'
    NOT NULL), so the job ran three times and failed with an IntegrityError, and its run stayed
    'running' for good; a run whose job failed otherwise (attempts used up, worker lost) did too."""
    service.start_server(workers=1)
    with service.client() as c:
        _pt_only_project(c, tmp_path)
        _upload(c, tmp_path, "pm", 1e20, seed=2, n_episodes=20)
        r = c.post("/projects/p/jobs", json={"kind": "train", "params": {
            "admission": "native", "batch_size": 64, "steps": 200, "log_every": 10, "nproc": nproc}})
        assert r.status_code == 202, r.text
        job = wait_job(c, r.json()["id"], timeout=120)
        assert job["status"] == "failed" and job["attempts"] == 1, job  # torchrun's ranks too: not retried
        assert "Diverged: the training loss is" in job["error"] and "lower learning rate" in job["error"]
        assert job["message"].startswith("Diverged: the training loss is")  # the reason, where every list shows it
        [run] = c.get("/runs", params={"project": "p"}).json()
        assert run["status"] == "failed" and run["finished_at"] and run["job_id"] == job["id"]
        assert c.get(f"/runs/{run['id']}/metrics").status_code == 200
        why = f"run {run['id']} failed before it had a checkpoint (job {job['id']}'s error says why)"
        r = c.get(f"/runs/{run['id']}/checkpoint")
        assert r.status_code == 409 and r.json()["detail"] == why  # not "no checkpoint yet"
        r = c.post("/projects/p/jobs", json={"kind": "evaluate", "params": {"run_id": run["id"]}})
        assert r.status_code == 409 and r.json()["detail"] == why
        # a bad number is told first, not after the 409 has been dealt with
        for kind, bad in (("evaluate", {"steps": 0}), ("diagnose_tm", {"n_chunks": 1})):
            r = c.post("/projects/p/jobs", json={"kind": kind, "params": {"run_id": run["id"], **bad}})
            assert r.status_code == 422 and r.json()["detail"].startswith(f"params.{next(iter(bad))} must be"), r.text


def test_more_ranks_than_the_worker_has_devices_fail_at_once_with_the_reason(service, tmp_path):
    # nproc=64 on this 2-CPU machine ran 64 ranks, each holding all the data: 17 GB of 24, slowly
    import torch
    from joblib import cpu_count

    have = torch.cuda.device_count() if torch.cuda.is_available() else cpu_count()
    if have >= 64:
        pytest.skip("this worker has 64 devices or more: no nproc the API takes is too many")
    service.start_server(workers=1)
    with service.client() as c:
        _pt_only_project(c, tmp_path)
        r = c.post("/projects/p/jobs", json={"kind": "train", "params": {
            "admission": "native", "steps": 50, "nproc": have + 1}})
        job = wait_job(c, r.json()["id"], timeout=60)
    assert job["status"] == "failed" and job["attempts"] == 1, job
    assert f"nproc {have + 1} asks for more ranks than this worker's {have} " in job["error"]
    assert f"give nproc {have} or less" in job["error"]
    assert processes_with("worker.ddp_train") == []  # no rank was started


def test_an_auto_diagnosis_of_the_data_its_boundary_was_read_from_ends_at_once(service, tmp_path):
    """A second auto-queued diagnosis of unchanged data (uploads in a row: the first job started
    after the last one) returns the current boundary instead of training the probe again; new
    pt data, other params or a diagnosis asked for by hand run in full."""
    service.start_server(workers=1)
    with service.client() as c:
        assert c.post("/projects", json={"name": "p", "action_horizon": 2}).status_code == 201
        _upload(c, tmp_path, "pt", 0.5, seed=1, n_episodes=20)
        first = wait_until(lambda: c.get("/projects/p/boundaries").json()["t_tm"], 300, "t_tm")
        n_runs = len(c.get("/runs", params={"project": "p"}).json())

        def diagnose(kind="diagnose_tm", **params):
            r = c.post("/projects/p/jobs", json={"kind": kind, "params": params})
            assert r.status_code == 202, r.text
            return wait_job(c, r.json()["id"], timeout=300)

        _upload(c, tmp_path, "pm", 1.0, seed=2, n_episodes=20)  # t_pm too, the same way
        t_pm = wait_until(lambda: c.get("/projects/p/boundaries").json()["t_pm"], 300, "t_pm")
        job = diagnose("diagnose_pm", auto=True)
        assert "up to date (boundary" in job["message"] and job["result"]["boundary_id"] == t_pm["id"], job
        assert job["result"]["t_pm_ci"] == [t_pm["ci_low"], t_pm["ci_high"]]
        again = diagnose(auto=True)
        assert again["status"] == "succeeded" and "up to date (boundary" in again["message"], again
        assert again["result"]["boundary_id"] == first["id"] and again["result"]["t_tm"] == first["value"]
        assert again["result"]["curve"] == c.get(f"/jobs/{first['job_id']}").json()["result"]["curve"]
        assert len(c.get("/runs", params={"project": "p"}).json()) == n_runs  # no probe trained
        assert c.get("/projects/p/boundaries").json()["t_tm"]["id"] == first["id"]
        # other probe training, or by hand: a new probe and a new boundary (by hand even with the
        # params and data of the boundary the one before it read)
        boundary_ids = []
        for job in (diagnose(auto=True, train_steps=300), diagnose(train_steps=300)):
            assert "up to date" not in job["message"], job
            boundary_ids.append(job["result"]["boundary_id"])
        assert first["id"] not in boundary_ids and len(set(boundary_ids)) == 2, boundary_ids
        assert len(c.get("/runs", params={"project": "p"}).json()) == n_runs + 2


def test_a_diagnosis_that_read_its_data_before_an_upload_records_a_stale_boundary(service, tmp_path):
    """A pm upload while diagnose_pm runs marks the boundary it finds stale, but the running job's
    boundary, read without that dataset, becomes the current one when it ends: stale from the
    start, so the boundaries never claim data they did not read."""
    service.start_server(workers=1)
    with service.client() as c:
        assert c.post("/projects", json={"name": "p", "action_horizon": 2, "auto_diagnose": False}).status_code == 201
        _upload(c, tmp_path, "pt", 0.5, seed=1, n_episodes=20)
        _upload(c, tmp_path, "pm", 1.0, seed=2, n_episodes=20)
        job = c.post("/projects/p/jobs", json={"kind": "diagnose_pm", "params": {"steps": 5000, "folds": 1}}).json()
        wait_until(lambda: c.get(f"/jobs/{job['id']}").json()["progress"] >= 0.05, 120, "the classifier to train")
        (tmp_path / "late").mkdir()
        late = _upload(c, tmp_path / "late", "pm", 1.0, seed=3, n_episodes=20)
        running = c.get(f"/jobs/{job['id']}").json()
        assert running["status"] == "running", running  # or what follows would not be this race
        done = wait_job(c, job["id"], timeout=300)
        assert done["status"] == "succeeded" and done["result"]["dataset_ids"] == {"pt": [1], "pm": [2]}, done
        b = c.get("/projects/p/boundaries").json()["t_pm"]
        assert b["job_id"] == job["id"] and b["stale"] is True and late not in b["dataset_ids"]["pm"]
        # named datasets are what was asked for: not stale for the ones left out
        named = wait_job(c, c.post("/projects/p/jobs", json={"kind": "diagnose_pm", "params": {
            "steps": 100, "pm_dataset_ids": [2]}}).json()["id"], timeout=300)
        b = c.get("/projects/p/boundaries").json()["t_pm"]
        assert (b["job_id"], b["stale"], b["dataset_ids"]) == (named["id"], False, {"pt": [1], "pm": [2]})
        # read with another σ than the project's (given, or the project's changed while it waited: a
        # diagnosis asked for by name keeps the σ it was queued with): stale, as a new σ makes t_pm
        other = wait_job(c, c.post("/projects/p/jobs", json={"kind": "diagnose_pm", "params": {
            "steps": 100, "pm_dataset_ids": [2], "sigma": 0.03}}).json()["id"], timeout=300)
        b = c.get("/projects/p/boundaries").json()["t_pm"]
        assert (b["job_id"], b["stale"], b["sigma"]) == (other["id"], True, 0.03)


def test_a_worker_whose_data_folder_is_not_the_services_neither_starts_nor_takes_its_jobs(service, tmp_path):
    # a worker "on another host": the service's database, a data folder of its own. It claimed
    # jobs and failed each one on a missing file, jobs a worker reading the service's folder ran
    import subprocess
    import sys

    from ..helpers import ROOT

    service.start_server()
    with service.client() as c:
        _pt_only_project(c, tmp_path)
        env = {**service.env, "E4P_DATA_DIR": str(tmp_path / "elsewhere"),
               "E4P_DATABASE_URL": f"sqlite:///{service.data_dir / 'e4p.sqlite3'}"}
        r = subprocess.run([sys.executable, "-m", "worker"], env=env, cwd=ROOT, capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 1, r.stdout + r.stderr
        assert f"this worker's data folder {tmp_path / 'elsewhere'} holds none of the files" in r.stderr
        assert "shared storage" in r.stderr and "Traceback" not in r.stderr
        jid = c.post("/projects/p/jobs", json={"kind": "describe", "params": {"dataset_id": 1}}).json()["id"]
        assert c.get(f"/jobs/{jid}").json()["status"] == "queued"

        # the service's own worker runs it; a file missing later (a folder that held only some of
        # them) fails its job with what to do, not "no such file"
        service.start_worker()
        assert wait_job(c, jid)["status"] == "succeeded"
        train, run = _train_past(c, 10, 120, steps=10)
        assert wait_job(c, train)["status"] == "succeeded"
        run = c.get(f"/runs/{run['id']}").json()
        blob = service.data_dir / "blobs" / "sha256" / run["checkpoint_sha256"][:2] / run["checkpoint_sha256"]
        blob.unlink()
        r = c.get(f"/runs/{run['id']}/checkpoint")
        assert r.status_code == 500 and "is not in this server's data folder" in r.json()["detail"], r.text
        jid = c.post("/projects/p/jobs", json={"kind": "evaluate", "params": {"run_id": run["id"]}}).json()["id"]
        job = wait_job(c, jid)
        assert job["status"] == "failed" and job["attempts"] == 1, job
        assert f"run {run['id']}'s checkpoint is not in this worker's data folder" in job["error"], job["error"]
        assert c.get("/projects/p/datasets").status_code == 200  # the server answers on
