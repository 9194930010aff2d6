"""e4p.client.Client and the station CLI against the real server process."""

import hashlib
import json
import multiprocessing
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import zipfile
from dataclasses import replace

import httpx
import numpy as np
import pytest

from e4p.client import Client, E4PError, pack_folder
from e4p.data import Frames, write_lerobot, write_parquet, write_zarr
from e4p.policy import FlowPolicy

import e4p.client

from ..helpers import ADMIN, ROOT, cancel_the_probe, gaussian_frames, make_frames, wait_until


@pytest.fixture
def live(service, tmp_path):
    service.start_server(workers=1)
    c = Client(service.url, ADMIN, state_dir=tmp_path / "state", backoff=0.2, retries=8)
    wait_until(lambda: c.healthz()["workers"] == 1, 30, "the worker to be seen")
    yield service, c
    c.close()


def test_a_folder_goes_up_without_its_camera_streams(tmp_path):
    root = write_lerobot(gaussian_frames(4, 30, 2, 1.0, 1), tmp_path / "ds")
    # and without the hidden folders of a Hub clone (git clone …/datasets/lerobot/pusht holds every file
    # again under .git/lfs/objects) or download (.cache/huggingface/), which went up with it
    for rel in ("videos/observation.images.top/chunk-000/file-000.mp4", "images/observation.images.top/0.png",
                ".git/lfs/objects/3f/a1/3fa1", ".git/HEAD", ".cache/huggingface/download/data/x.parquet.metadata"):
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(b"\0" * 1000)
    names = zipfile.ZipFile(pack_folder(root, tmp_path)).namelist()
    assert names and all(n.startswith(("ds/data/", "ds/meta/")) for n in names), names
    assert "ds/meta/info.json" in names


def test_every_call_of_the_contract(live, tmp_path):
    svc, c = live
    assert c.healthz() == {"status": "ok", "workers": 1, "version": e4p.__version__}
    [w] = c.workers()
    assert w["alive"] and w["job_id"] is None and "describe" in w["kinds"]
    c.create_project("p", action_horizon=2, auto_diagnose=False)
    assert [p["name"] for p in c.projects()] == ["p"] and c.project("p")["action_horizon"] == 2
    pt = c.upload(write_parquet(gaussian_frames(10, 30, 2, 1.0, 1), tmp_path / "pt.parquet"), "p", "pt")
    folder = write_lerobot(gaussian_frames(6, 30, 2, 2.0, 2), tmp_path / "pm_lerobot")
    with pytest.raises(E4PError) as e:  # a folder, packed on the fly, but with a task index pt lacks
        c.upload(folder, "p", "pm")
    assert e.value.status == 422 and "must share one layout" in str(e.value)
    assert "but the datasets of project 'p' have 2 action values and 2 context values" in str(e.value)  # not 'p''s
    c.create_project("q", action_horizon=2)
    assert c.upload(folder, "q", "pm", name="umi-day1", resumable=False)["format"] == "lerobot-v3.0"
    c.create_project("r", action_horizon=2)
    assert c.upload(folder, "r", "pm")["name"] == "pm_lerobot"  # the folder's name, not that of its zip
    plug = write_zarr(gaussian_frames(6, 30, 2, 2.0, 3), tmp_path / "plug.zarr.zip")  # no task_index column
    tm = c.upload(plug, "q", "tm", task_index=1)  # resumable: the task goes in the tus metadata
    assert tm["task_index"] == 1 and tm["stats"]["context_stats"]["max"][-1] == 1
    assert c.upload(plug, "q", "tm", task_index=1, resumable=False)["id"] == tm["id"]  # the same bytes and task
    pm = c.upload(write_parquet(gaussian_frames(6, 30, 2, 2.0, 2), tmp_path / "pm.parquet"), "p", "pm",
                  name="umi-day1", resumable=False)
    assert pm["name"] == "umi-day1"
    assert {d["id"] for d in c.datasets("p")} == {pt["id"], pm["id"]} and c.dataset(pt["id"])["n_episodes"] == 10
    assert [d["id"] for d in c.datasets("p", source="pm")] == [pm["id"]]

    job = c.wait(c.submit("p", "describe", {"dataset_id": pt["id"]}), timeout=60)
    assert job["status"] == "succeeded" and c.job(job["id"])["result"]["dataset_id"] == pt["id"]
    assert [j["id"] for j in c.jobs(project="p", kind="describe")] == [job["id"]]

    assert c.boundaries("p") == {"t_pm": None, "t_tm": None}
    r = c.post_reliance_curves("p", [0, 0.5, 1], [1, 0.4, 0], [0, 0.6, 1], source="lab probe")
    assert c.boundaries("p")["t_tm"]["value"] == pytest.approx(r["t_tm"]["value"])
    assert c.curves("p", "reliance")["source"] == "lab probe"
    assert len(c.boundary_history("p", "t_tm")) == 1
    assert c.admission("p")["tm"] == [0.0, r["t_tm"]["value"]] and "TimeSampler" in c.admission("p", "lerobot")
    pm_job = c.wait(c.diagnose("p", "pm", n_bootstrap=20, steps=100, folds=3, repeats=2), timeout=120)
    assert pm_job["status"] == "succeeded" and c.curves("p", "auc", job_id=pm_job["id"])["job_id"] == pm_job["id"]
    # cross-fitted: each of the 3 classifiers scored the episodes it did not train on, so all are held out;
    # twice, and t_pm is read off the mean of the two repeats' curves
    auc = c.curves("p", "auc", job_id=pm_job["id"])
    assert auc["folds"] == 3 and auc["repeats"] == 2 and len(auc["t_pm_repeats"]) == 2
    assert auc["auc"] == pytest.approx(np.mean(auc["auc_repeats"], axis=0), abs=1e-12)
    assert {k: c.boundaries("p")["t_pm"]["settings"][k] for k in ("folds", "repeats")} == {"folds": 3, "repeats": 2}
    held_out = c.curves("p", "auc", job_id=pm_job["id"])["n_episodes"]
    assert (held_out["pt_test"], held_out["pm_test"]) == (c.dataset(pt["id"])["n_episodes"], pm["n_episodes"])

    run_job = c.wait(c.train("p", "e4p", sources=["pt", "pm"], steps=40, log_every=10), timeout=120)
    assert run_job["status"] == "succeeded", run_job
    run_id = run_job["result"]["run_id"]
    assert c.run(run_id)["windows"]["pm"][0] == pytest.approx(c.boundaries("p")["t_pm"]["value"])
    assert c.metrics(run_id)["step"] == [10, 20, 30, 40]
    assert c.checkpoint(run_id, tmp_path / "policy.safetensors").stat().st_size == c.run(run_id)["checkpoint_size"]
    # a folder named with its trailing slash is made and holds it, where Path() had dropped the slash
    assert c.checkpoint(run_id, f"{tmp_path}/ckpts/") == tmp_path / "ckpts" / f"run-{run_id}.safetensors"
    ev = c.wait(c.evaluate("p", run_id), timeout=60)
    assert c.compare("p", [run_id])["runs"][0]["action_mse"] == ev["result"]["action_mse"]
    assert [r["id"] for r in c.runs("p")] == [run_id]

    long = c.train("p", "native", steps=100000)
    assert c.cancel(long["id"])["cancel_requested"] is True
    assert c.wait(long, timeout=30)["status"] == "cancelled"
    with pytest.raises(E4PError, match=r"\(train\) cancelled"):
        c.wait(long, check=True)  # for scripts: a job that did not succeed raises

    k = c.create_key("reader", ["read"], ["p"])
    assert any(x["id"] == k["id"] for x in c.keys())
    assert c.revoke_key(k["id"])["revoked_at"] is not None
    c.delete_dataset(pm["id"])
    with pytest.raises(E4PError) as e:
        c.dataset(pm["id"])
    assert e.value.status == 404


def test_waiting_on_a_job_that_no_worker_will_take_says_so_once(service, tmp_path, monkeypatch, caplog):
    service.start_server(workers=0)
    monkeypatch.setattr(e4p.client, "ASK_FOR_WORKERS_AFTER_S", 0.5)  # 10 s for a station
    with Client(service.url, ADMIN, state_dir=tmp_path / "state") as c:
        c.create_project("p", action_horizon=2, auto_diagnose=False)
        job = c.submit("p", "sleep", {"seconds": 0.2})
        with pytest.raises(TimeoutError, match="still queued after 3 s: queued, and no worker is running to take it"):
            c.wait(job, timeout=3, progress=False, max_poll=0.2)
        said = [r.getMessage() for r in caplog.records if r.name == "e4p.client"]
        assert said == [f"job {job['id']} is queued and the server has no worker running: start one (`e4p worker`, "
                        "or `e4p serve --workers 1`) and the job will run"]
        r = _cli(service, "jobs")
        assert r.returncode == 0 and "no worker is running: the 1 queued job(s) wait until one starts" in r.stderr
        service.start_worker()
        assert c.wait(job, timeout=60, progress=False)["status"] == "succeeded"


def test_waiting_on_a_job_rides_out_a_server_restart(service, tmp_path, caplog):
    # `e4p train --wait` for an hour: the server restarted for an upgrade under it must not end the
    # wait while the job runs on in the worker (few retries here, so the outage outlasts them)
    service.start_server(workers=0)
    service.start_worker()
    with Client(service.url, ADMIN, retries=1, backoff=0.05, state_dir=tmp_path / "state") as c:
        c.create_project("p", action_horizon=2, auto_diagnose=False)
        job = c.submit("p", "sleep", {"seconds": 6})
        wait_until(lambda: c.job(job["id"])["status"] == "running", 30, "the job running")
        out: dict = {}
        waiting = threading.Thread(target=lambda: out.update(c.wait(job, timeout=120, progress=False,
                                                                    max_poll=0.2)))
        waiting.start()
        time.sleep(0.5)
        service.server.stop()
        time.sleep(3)  # the server away: each poll fails after its retry
        service.start_server(workers=0)
        waiting.join(90)
        assert out.get("status") == "succeeded", out
    said = [r.getMessage() for r in caplog.records if r.name == "e4p.client"]
    assert len(said) == 2 and said[0].startswith("the server stopped answering") and f"job {job['id']}" in said[0]
    assert said[1].startswith(f"the server answers again; job {job['id']} is")
    # a job the server never showed (a wrong id, a wrong address) still fails at once
    with Client(service.url, ADMIN, retries=0, state_dir=tmp_path / "state") as c, pytest.raises(E4PError) as e:
        c.wait(999, progress=False)
    assert e.value.status == 404


def test_the_server_address_as_people_type_it(live, tmp_path):
    svc, _ = live
    host_port = svc.url.removeprefix("http://")
    for typed in (svc.url + "/api/v1/", host_port, f" {svc.url}/ "):  # the API's path (was a 404), no scheme
        with Client(typed, ADMIN, state_dir=tmp_path) as c:
            assert c.base_url == svc.url and c.projects() == []
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        nobody = f"http://127.0.0.1:{s.getsockname()[1]}"
    with Client(nobody, ADMIN, retries=1, backoff=0.01, state_dir=tmp_path) as c, pytest.raises(E4PError) as e:
        c.projects()
    assert e.value.status is None and f"2 tries at {nobody} (is e4p serve running there?" in str(e.value)


def test_refusals_carry_the_servers_message(live, tmp_path):
    svc, c = live
    c.create_project("p", action_horizon=2, auto_diagnose=False)
    reader = Client(svc.url, c.create_key("reader", ["read"], ["p"])["key"], state_dir=tmp_path / "s2")
    with pytest.raises(E4PError) as e:
        reader.upload(write_parquet(make_frames(), tmp_path / "a.parquet"), "p", "pt")
    assert e.value.status == 403 and "lacks the 'upload' scope" in str(e.value)
    (tmp_path / "bad.bin").write_bytes(b"not a dataset at all")
    with pytest.raises(E4PError) as e:
        c.upload(tmp_path / "bad.bin", "p", "pt")
    assert e.value.status == 422 and "not a Parquet file, zip or tar" in str(e.value)
    for src, seed in (("pt", 1), ("pm", 2)):
        c.upload(write_parquet(gaussian_frames(4, 20, 2, 1.0, seed), tmp_path / f"{src}.parquet"), "p", src)
    with pytest.raises(E4PError) as e:
        c.train("p", "e4p")
    assert e.value.status == 409 and "has no t_pm yet" in str(e.value)
    with pytest.raises(E4PError) as e:  # FastAPI's validation list, each field with its message
        c.create_project("q", action_horizon=0, sigma=2)
    assert e.value.status == 422 and str(e.value).endswith(
        "action_horizon: Input should be greater than or equal to 1; sigma: Input should be less than 0.5")
    with pytest.raises(E4PError) as e:  # a model check's message as it is, without pydantic's prefix
        c.create_project("q", context_keys=["action"])
    assert str(e.value).endswith(": the action column 'action' cannot also be context: the policy and the "
                                 "diagnostics would be shown the action they are to predict")


class LoseFirstAnswer(httpx.HTTPTransport):
    """A real connection whose first answer to a matching request is lost on the way back."""

    error = httpx.ReadError  # the connection reset after the server answered

    def __init__(self, match: str):
        super().__init__()
        self.match, self.lost = match, 0

    def loses(self, request) -> bool:
        return request.method == "POST" and self.match in request.url.path

    def before_losing(self) -> None:
        """What happens on the server between its answer and the client's next request."""

    def handle_request(self, request):
        loses = self.loses(request)
        response = super().handle_request(request)
        if loses and not self.lost:
            response.read()
            self.before_losing()
            self.lost += 1
            raise self.error("the server's answer was lost on its way back", request=request)
        return response


def test_retries_after_a_lost_answer_do_not_duplicate(live, tmp_path):
    svc, c = live
    flaky = Client(svc.url, ADMIN, transport=LoseFirstAnswer("/projects"), backoff=0.1, state_dir=tmp_path / "s")
    # the retry of a created project gets its 201 back (before, a 409 "already exists" raised)
    assert flaky.create_project("p", action_horizon=2, auto_diagnose=False)["name"] == "p"
    assert flaky.http._transport.lost == 1
    body = write_parquet(make_frames(), tmp_path / "a.parquet")
    for match in ("/datasets", "/jobs"):
        flaky = Client(svc.url, ADMIN, transport=LoseFirstAnswer(match), backoff=0.1, state_dir=tmp_path / "s")
        if match == "/datasets":
            ds = flaky.upload(body, "p", "pt", resumable=False)
        else:
            flaky.submit("p", "describe", {"dataset_id": ds["id"]})
        assert flaky.http._transport.lost == 1
    flaky = Client(svc.url, ADMIN, transport=LoseFirstAnswer("/curves"), backoff=0.1, state_dir=tmp_path / "s")
    flaky.post_reliance_curves("p", [0.0, 0.5, 1.0], [1.0, 0.5, 0.0], [0.0, 0.5, 1.0])
    assert flaky.http._transport.lost == 1
    assert len(c.datasets("p")) == 1 and len(c.jobs(project="p")) == 1
    assert len(c.projects()) == 1 and len(c.boundary_history("p", "t_tm")) == 1
    # a new key's answer holds its secret, kept nowhere: the retry is told which key was made
    flaky = Client(svc.url, ADMIN, transport=LoseFirstAnswer("/keys"), backoff=0.1, state_dir=tmp_path / "s")
    with pytest.raises(E4PError) as e:
        flaky.create_key("station-9", ["upload"], ["p"])
    made = [k for k in c.keys() if k["name"] == "station-9"]
    assert len(made) == 1 and e.value.status == 409
    assert f"already created key {made[0]['id']}" in str(e.value) and f"revoke key {made[0]['id']}" in str(e.value)


def test_resumable_upload_survives_a_server_restart(live, tmp_path):
    svc, c = live
    c.create_project("p", action_horizon=2, auto_diagnose=False)
    path = write_parquet(gaussian_frames(400, 300, 2, 1.0, 3), tmp_path / "big.parquet")
    size = path.stat().st_size
    part_dir = svc.data_dir / "uploads"

    def crash_midway():
        deadline = time.time() + 60
        while time.time() < deadline:
            parts = list(part_dir.glob("*.part"))
            if parts and parts[0].stat().st_size >= size // 3:
                svc.server.kill()
                svc.start_server(workers=0)
                return
            time.sleep(0.01)

    t = threading.Thread(target=crash_midway)
    t.start()
    ds = c.upload(path, "p", "pt", chunk_size=256 * 1024)
    t.join()
    assert ds["size_bytes"] == size and ds["n_episodes"] == 400
    # the restarted server received only the rest of the file, not all of it again
    received = next(float(line.split()[-1]) for line in httpx.get(svc.url + "/metrics").text.splitlines()
                    if line.startswith("e4p_upload_bytes_total"))
    assert 0 < received < size


def test_an_upload_cut_off_by_its_keys_revocation_resumes_with_the_new_key(live, tmp_path):
    # a station's key rotated mid-upload: the 401 made the client forget the upload, so the next
    # `e4p upload` with the new key sent the whole file again (and the old upload held its bytes
    # on the server's disk until it expired)
    svc, admin = live
    admin.create_project("p", action_horizon=2, auto_diagnose=False)
    path = write_parquet(gaussian_frames(400, 300, 2, 1.0, 3), tmp_path / "big.parquet")
    size, chunk = path.stat().st_size, 256 * 1024
    old, new = (admin.create_key(name, ["upload", "read"], ["p"]) for name in ("station-old", "station-new"))

    def revoke_midway():
        deadline = time.time() + 60
        while time.time() < deadline:
            parts = list((svc.data_dir / "uploads").glob("*.part"))
            if parts and parts[0].stat().st_size >= size // 3:
                admin.revoke_key(old["id"])
                return
            time.sleep(0.01)

    t = threading.Thread(target=revoke_midway)
    t.start()
    with Client(svc.url, old["key"], state_dir=tmp_path / "station", backoff=0.2) as c:
        with pytest.raises(E4PError) as e:
            c.upload(path, "p", "pt", chunk_size=chunk)
    t.join()
    assert e.value.status == 401
    with Client(svc.url, new["key"], state_dir=tmp_path / "station", backoff=0.2) as c:
        ds = c.upload(path, "p", "pt", chunk_size=chunk)
    assert ds["size_bytes"] == size
    received = next(float(line.split()[-1]) for line in httpx.get(svc.url + "/metrics").text.splitlines()
                    if line.startswith("e4p_upload_bytes_total"))
    assert received <= size + 2 * chunk  # the rest of the file, not all of it again
    assert list((svc.data_dir / "uploads").glob("*.part")) == []


class DropAfterPatches(httpx.HTTPTransport):
    """A real connection that goes down for good after `n` PATCHes (a station's network lost)."""

    def __init__(self, n: int):
        super().__init__()
        self.n, self.patches = n, 0

    def handle_request(self, request):
        if request.method == "PATCH":
            self.patches += 1
            if self.patches > self.n:
                raise httpx.ConnectError("network unreachable", request=request)
        return super().handle_request(request)


class AppendAfterFirstPatch(httpx.HTTPTransport):
    """A real connection; after the first PATCH the file grows, as one a recorder still writes."""

    def __init__(self, path):
        super().__init__()
        self.path, self.patches = path, 0

    def handle_request(self, request):
        response = super().handle_request(request)
        if request.method == "PATCH":
            self.patches += 1
            if self.patches == 1:
                with open(self.path, "ab") as f:
                    f.write(b"\0" * 100_000)
        return response


def test_a_file_that_grows_while_it_goes_up_sends_the_bytes_it_was_hashed_with(live, tmp_path):
    svc, c = live
    c.create_project("p", action_horizon=2, auto_diagnose=False)
    path = write_parquet(gaussian_frames(40, 30, 2, 1.0, 3), tmp_path / "a.parquet")
    want = hashlib.sha256(path.read_bytes()).hexdigest()
    with Client(svc.url, ADMIN, state_dir=tmp_path / "s", transport=AppendAfterFirstPatch(path)) as grows:
        ds = grows.upload(path, "p", "pt", chunk_size=16 * 1024)  # was a 413: chunk runs past Upload-Length
    assert ds["sha256"] == want and ds["n_episodes"] == 40


def _received(svc) -> float:
    return next(float(line.split()[-1]) for line in httpx.get(svc.url + "/metrics").text.splitlines()
                if line.startswith("e4p_upload_bytes_total"))


def test_a_refused_upload_is_told_before_the_file_is_hashed(live, tmp_path, capfd):
    """A misspelt project, a source or key refused, a file over the limit: told after hashing the
    whole file (minutes for 20 GiB on a CPU without SHA instructions), now at once."""
    svc, c = live
    c.create_project("p", action_horizon=2, auto_diagnose=False)
    path = write_parquet(gaussian_frames(40, 30, 2, 1.0, 3), tmp_path / "a.parquet")
    reader = c.create_key("reader", ["read"], ["p"])
    with Client(svc.url, reader["key"], state_dir=tmp_path / "state", backoff=0.2) as no_upload:
        for client, project, source, status in ((c, "q", "pt", 404), (c, "p", "xx", 422),
                                                (no_upload, "p", "pt", 403)):
            with pytest.raises(E4PError) as e:
                client.upload(path, project, source, progress=True)
            assert e.value.status == status
            assert "hash a.parquet" not in capfd.readouterr().err
    assert list((svc.data_dir / "uploads").glob("*.part")) == []
    ds = c.upload(path, "p", "pt", progress=True)  # and one that goes through: hashed beside its bar
    assert "upload a.parquet" in (err := capfd.readouterr().err) and "hash a.parquet" not in err
    assert ds["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()


def test_an_interrupted_upload_resumes_without_hashing_the_file_again(live, tmp_path, capfd):
    svc, c = live
    c.create_project("p", action_horizon=2, auto_diagnose=False)
    path = write_parquet(gaussian_frames(400, 300, 2, 1.0, 3), tmp_path / "big.parquet")
    size, chunk = path.stat().st_size, 256 * 1024
    state = tmp_path / "station"
    want = hashlib.sha256(path.read_bytes()).hexdigest()
    with Client(svc.url, ADMIN, state_dir=state, backoff=0.05, retries=2, transport=DropAfterPatches(3)) as cut:
        with pytest.raises(E4PError, match="resumes from there"):
            cut.upload(path, "p", "pt", chunk_size=chunk, progress=True)
    assert "hash big.parquet" not in capfd.readouterr().err  # hashed beside the upload, not before it
    # the upload left to resume is kept under the file's digest, and the digest under the file
    assert list(json.loads((state / "digests.json").read_text()).values()) == [want]
    assert [k.rsplit("|", 1)[1] for k in json.loads((state / "uploads.json").read_text())] == [want]
    with Client(svc.url, ADMIN, state_dir=state, backoff=0.2) as again:
        ds = again.upload(path, "p", "pt", chunk_size=chunk, progress=True)
    assert "hash big.parquet" not in capfd.readouterr().err  # it asked the server where it stood, at once
    assert ds["sha256"] == want and ds["size_bytes"] == size
    assert _received(svc) <= size + chunk  # the rest of the file, not all of it again
    assert json.loads((state / "digests.json").read_text()) == {}  # kept only while it may be resumed

    # the same bytes elsewhere (copied to another disk) are hashed, and resume the upload of their digest
    path2 = write_parquet(gaussian_frames(400, 300, 2, 1.0, 4), tmp_path / "big2.parquet")
    with Client(svc.url, ADMIN, state_dir=state, backoff=0.05, retries=2, transport=DropAfterPatches(3)) as cut:
        with pytest.raises(E4PError, match="resumes from there"):
            cut.upload(path2, "p", "pt", chunk_size=chunk)
    copy = tmp_path / "copied" / "big2.parquet"
    copy.parent.mkdir()
    copy.write_bytes(path2.read_bytes())
    before = _received(svc)
    with Client(svc.url, ADMIN, state_dir=state, backoff=0.2) as again:
        ds2 = again.upload(copy, "p", "pt", chunk_size=chunk, progress=True)
    assert "hash big2.parquet" in capfd.readouterr().err  # first: an unfinished upload of its size may be it
    assert ds2["sha256"] == hashlib.sha256(copy.read_bytes()).hexdigest() != ds["sha256"]
    assert _received(svc) - before <= copy.stat().st_size - 2 * chunk  # the 3 chunks sent before: not again
    assert list((svc.data_dir / "uploads").glob("*.part")) == []  # the upload it made to ask first: removed


class CtrlCAfterPatches(DropAfterPatches):
    """A real connection whose station is stopped (Ctrl-C) during its PATCH after the `n`th, once
    `before` (if given) has returned."""

    def __init__(self, n: int, before=None):
        super().__init__(n)
        self.before = before

    def handle_request(self, request):
        try:
            return super().handle_request(request)
        except httpx.ConnectError:
            if self.before is not None:
                self.before()
            raise KeyboardInterrupt from None


class HeldHash:
    """The client's real SHA-256 of a file, begun only once `go` is set; `done` is set as it ends."""

    def __init__(self):
        self.go, self.done = threading.Event(), threading.Event()
        self.real = e4p.client.sha256_file

    def __call__(self, *args, **kwargs):
        self.go.wait(60)
        try:
            return self.real(*args, **kwargs)
        finally:
            self.done.set()

    def finish(self) -> None:
        self.go.set()
        assert self.done.wait(60)


@pytest.mark.parametrize("hashed", [False, True], ids=["before-its-digest", "after-its-digest"])
def test_an_upload_stopped_while_its_digest_is_hashed_beside_it_resumes(live, tmp_path, monkeypatch, hashed):
    svc, c = live
    c.create_project("p", action_horizon=2, auto_diagnose=False)
    path = write_parquet(gaussian_frames(400, 300, 2, 1.0, 3), tmp_path / "big.parquet")
    size, chunk = path.stat().st_size, 256 * 1024
    digest, ident = hashlib.sha256(path.read_bytes()).hexdigest(), e4p.client._file_identity(path)
    state = tmp_path / "station"
    state.mkdir()
    # an upload of another file this size, left unfinished and forgotten by the server since: it
    # cannot hold these bytes, so it is forgotten here too and the file is not hashed first for it
    gone = f"{svc.url}|p|pt|{'0' * 64}"
    (state / "uploads.json").write_text(json.dumps({gone: f"{svc.url}/api/v1/uploads/{'f' * 32}"}))
    held = HeldHash()
    monkeypatch.setattr(e4p.client, "sha256_file", held)
    transport = CtrlCAfterPatches(3, before=held.finish if hashed else None)
    with Client(svc.url, ADMIN, state_dir=state, transport=transport) as stopped:
        with pytest.raises(KeyboardInterrupt):
            stopped.upload(path, "p", "pt", chunk_size=chunk)
    kept = json.loads((state / "uploads.json").read_text())
    digests = json.loads((state / "digests.json").read_text()) if (state / "digests.json").exists() else {}
    if hashed:  # kept as a hashed file's is: by its digest, which is kept under the file
        assert list(kept) == [f"{svc.url}|p|pt|{digest}"] and digests == {ident: digest}
    else:  # the Ctrl-C waited for no hash: kept by the file's identity
        assert list(kept) == [f"{svc.url}|p|pt|file {ident}"] and digests == {}
    held.go.set()  # the next upload's hash (the stopped one's ends at its first block)
    with Client(svc.url, ADMIN, state_dir=state, backoff=0.2) as again:
        ds = again.upload(path, "p", "pt", chunk_size=chunk)
    assert ds["sha256"] == digest and ds["size_bytes"] == size
    assert _received(svc) <= size + chunk  # the rest of the file, not all of it again
    assert json.loads((state / "uploads.json").read_text()) == {}
    assert list((svc.data_dir / "uploads").glob("*.part")) == []


class CorruptSecondChunk(httpx.HTTPTransport):
    """A real connection that flips one byte of the second tus chunk on the way, once. `listed`, where
    given, is what the server's tus discovery (OPTIONS) is made to answer: the checksum algorithms an
    older server lists, or None for a proxy that refuses OPTIONS (405)."""

    def __init__(self, listed: str | None = "as served"):
        super().__init__()
        self.listed = listed
        self.patches, self.corrupted, self.refused, self.checksums = 0, 0, 0, set()

    def handle_request(self, request):
        if request.method == "OPTIONS" and self.listed != "as served":
            if self.listed is None:
                return httpx.Response(405, json={"detail": "Method Not Allowed"}, request=request)
            return httpx.Response(204, headers={"Tus-Resumable": "1.0.0", "Tus-Checksum-Algorithm": self.listed},
                                  request=request)
        if request.method == "PATCH":
            self.patches += 1
            self.checksums.add(request.headers["Upload-Checksum"].split()[0])
            if self.patches == 2:
                body = bytearray(request.read())
                body[len(body) // 2] ^= 0xFF
                request = httpx.Request("PATCH", request.url, headers=request.headers, content=bytes(body))
                self.corrupted += 1
        response = super().handle_request(request)
        self.refused += response.status_code == 460
        return response


# CRC32C where the server lists it; SHA-1, which every tus server takes, from e4p's servers before it
# (which listed these) and through a proxy that refuses tus discovery
@pytest.mark.parametrize("listed, checksum", [("as served", "crc32c"), ("sha1,sha256,md5", "sha1"), (None, "sha1")])
def test_a_chunk_corrupted_on_the_way_is_caught_by_its_checksum_and_sent_again(live, tmp_path, listed, checksum):
    svc, c = live
    c.create_project("p", action_horizon=2, auto_diagnose=False)
    path = write_parquet(gaussian_frames(40, 300, 2, 1.0, 3), tmp_path / "a.parquet")
    flaky = Client(svc.url, ADMIN, transport=CorruptSecondChunk(listed), backoff=0.1, state_dir=tmp_path / "s")
    ds = flaky.upload(path, "p", "pt", chunk_size=64 * 1024)
    sent = flaky.http._transport
    assert (sent.corrupted, sent.refused) == (1, 1)  # the server's 460, and the chunk again
    assert sent.checksums == {checksum}
    assert ds["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest() and ds["n_episodes"] == 40


class LoseTheValidatedAnswer(LoseFirstAnswer):
    """A real connection whose answer to an upload's last bytes (the one that waits for the server's
    validating read) times out once, after the server has sent it; it keeps each request's read timeout."""

    error = httpx.ReadTimeout

    def __init__(self, size: int):
        super().__init__("/datasets")
        self.size, self.read_timeouts = size, {}

    def loses(self, request) -> bool:
        final = super().loses(request) or (
            request.method == "PATCH" and request.headers.get("Upload-Offset") is not None
            and int(request.headers["Upload-Offset"]) + int(request.headers["Content-Length"]) == self.size)
        self.read_timeouts.setdefault(f"{request.method} {'final' if final else 'chunk'}",
                                      request.extensions["timeout"]["read"])
        return final


def test_an_upload_whose_validated_answer_is_lost_or_slow_still_gets_its_dataset(live, tmp_path):
    svc, c = live
    c.create_project("p", action_horizon=2, auto_diagnose=False)
    path = write_parquet(gaussian_frames(40, 300, 2, 1.0, 3), tmp_path / "a.parquet")
    size = path.stat().st_size
    for resumable, final in ((True, "PATCH final"), (False, "POST final")):
        lossy = LoseTheValidatedAnswer(size)
        flaky = Client(svc.url, ADMIN, transport=lossy, backoff=0.1, state_dir=tmp_path / "s", timeout=30.0)
        ds = flaky.upload(path, "p", "pt", chunk_size=64 * 1024, resumable=resumable)  # was a TypeError (tus)
        assert lossy.lost == 1 and ds["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
        # the answer to the last bytes waits the longer the file is: 30 s and a minute a GiB here
        assert lossy.read_timeouts[final] == pytest.approx(30.0 + size / 2**30 * 60.0)
        assert lossy.read_timeouts.get("PATCH chunk", 30.0) == 30.0
        assert [d["id"] for d in c.datasets("p")] == [ds["id"]]
        c.delete_dataset(ds["id"])
    # the dataset deleted before the lost answer is asked for: said, and the next try stores it anew (the
    # resume state kept pointing at the finished upload, and every try ended there)
    lossy = LoseTheValidatedAnswer(size)
    lossy.before_losing = lambda: c.delete_dataset(c.datasets("p")[0]["id"])
    flaky = Client(svc.url, ADMIN, transport=lossy, backoff=0.1, state_dir=tmp_path / "s")
    with pytest.raises(E4PError, match="has been deleted since; upload the file again"):
        flaky.upload(path, "p", "pt", chunk_size=64 * 1024)
    again = Client(svc.url, ADMIN, state_dir=tmp_path / "s").upload(path, "p", "pt", chunk_size=64 * 1024)
    assert [d["id"] for d in c.datasets("p")] == [again["id"]]
    c.delete_dataset(again["id"])
    # a last chunk that fails its validation, its answer lost: the upload's state says why
    (tmp_path / "bad.bin").write_bytes(b"garbage" * 10_000)
    lossy = LoseTheValidatedAnswer(70_000)
    flaky = Client(svc.url, ADMIN, transport=lossy, backoff=0.1, state_dir=tmp_path / "s")
    with pytest.raises(E4PError) as e:
        flaky.upload(tmp_path / "bad.bin", "p", "pt", chunk_size=64 * 1024)
    assert lossy.lost == 1 and e.value.status == 422 and "not a Parquet file, zip or tar" in str(e.value)
    assert c.datasets("p") == []


def test_an_upload_goes_on_where_the_resume_state_cannot_be_kept(live, tmp_path, caplog):
    """A station in a container with a read-only home (here: the state folder's parent is a
    file): the client could not write ~/.cache/e4p and no resumable upload could start."""
    svc, c = live
    c.create_project("ro", action_horizon=2, auto_diagnose=False)
    (tmp_path / "home").write_text("a file, not a folder")
    station = Client(svc.url, ADMIN, state_dir=tmp_path / "home" / ".cache" / "e4p")
    for seed in (1, 2):
        path = write_parquet(gaussian_frames(6, 30, 2, 1.0, seed), tmp_path / f"r{seed}.parquet")
        assert station.upload(path, "ro", "pt")["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    said = [r.getMessage() for r in caplog.records if "resume state" in r.getMessage()]
    assert len(said) == 1 and "set E4P_STATE_DIR to a folder it may write" in said[0]  # once, not per chunk
    assert len(c.datasets("ro")) == 2


def test_a_station_key_that_may_only_upload_gets_its_dataset_back(live, tmp_path):
    """A key with the upload scope alone: a resumable upload stored the dataset and then raised a
    403 (the client read the dataset back by GET /datasets/{id}, which needs `read`), so `e4p
    upload` failed with the data stored. The upload's own state now describes it."""
    svc, c = live
    c.create_project("st", action_horizon=2, auto_diagnose=False)
    station = c.create_key("station-up", ["upload"], ["st"])["key"]
    up = Client(svc.url, station, state_dir=tmp_path / "s")
    for seed, resumable in ((1, True), (2, False)):
        path = write_parquet(gaussian_frames(6, 30, 2, 1.0, seed), tmp_path / f"u{seed}.parquet")
        ds = up.upload(path, "st", "pt", resumable=resumable)
        assert ds["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest() and ds["n_frames"] == 180
        assert ds == c.dataset(ds["id"])  # as a reading key sees it
    with pytest.raises(E4PError, match="lacks the 'read' scope"):
        up.dataset(ds["id"])  # the key still reads nothing else
    path = write_parquet(gaussian_frames(6, 30, 2, 1.0, 3), tmp_path / "u3.parquet")
    r = _cli(svc, "upload", str(path), "--project", "st", "--source", "pt", env_extra={"E4P_API_KEY": station})
    assert r.returncode == 0 and "dataset 3 of st" in r.stdout, r.stderr
    assert len(c.datasets("st")) == 3


class AnswerLateToTheLastChunk(httpx.HTTPTransport):
    """A real connection on which the tus upload's last chunk is sent in full, but its answer
    (which waits for the server's validating read) is not waited for: the client's read times
    out at once, while the server is still validating. Keeps what the upload's state said."""

    def __init__(self, size: int):
        super().__init__()
        self.size, self.said, self.sent = size, [], None

    def handle_request(self, request):
        if request.method == "PATCH" and int(request.headers["Upload-Offset"]) + int(
                request.headers["Content-Length"]) == self.size and self.sent is None:
            self.sent = threading.Thread(target=lambda: super(AnswerLateToTheLastChunk, self).handle_request(
                request).read())
            self.sent.start()
            # the read times out once the server holds the whole chunk (it fsyncs it, then validates):
            # a fixed 50 ms was, on a loaded machine, before the chunk was all sent
            head = {k: request.headers[k] for k in ("Authorization", "Tus-Resumable")}
            while int(httpx.head(str(request.url), headers=head).headers["Upload-Offset"]) < self.size:
                time.sleep(0.01)
            raise httpx.ReadTimeout("no answer yet: the server is validating", request=request)
        response = super().handle_request(request)
        if request.method == "GET" and "/uploads/" in request.url.path:
            response.read()
            self.said.append(response.json()["status"])
        return response


def test_a_tus_upload_whose_answer_times_out_while_the_server_validates_waits_for_the_validation(live, tmp_path):
    """The client asks the upload's state while the server is still validating it, and waits: only
    the case where the answer is lost after the server finished was exercised."""
    svc, c = live
    c.create_project("v", action_horizon=2, auto_diagnose=False)
    path = write_parquet(gaussian_frames(2000, 500, 14, 1.0, 3), tmp_path / "big.parquet")  # ~110 MB
    size = path.stat().st_size
    late = AnswerLateToTheLastChunk(size)
    ds = Client(svc.url, ADMIN, transport=late, backoff=0.05, state_dir=tmp_path / "s").upload(
        path, "v", "pt", chunk_size=32 << 20)
    late.sent.join(60)
    # "open" while the server fsyncs the chunk it holds whole, then "validating" until it is "finished"
    first = late.said.index("validating")
    assert set(late.said[:first]) <= {"open"} and late.said[-1] == "finished", late.said
    assert ds["n_frames"] == 2000 * 500 and [d["id"] for d in c.datasets("v")] == [ds["id"]]


class ServerStoppedWhileItFsyncedTheLastChunk(httpx.HTTPTransport):
    """The last chunk reaches the server's file whole, and the server stops before it takes the
    upload for validation (killed while it fsynced the chunk): the part file holds every byte, the
    upload is open, and the PATCH has no answer."""

    def __init__(self, part_dir):
        super().__init__()
        self.part_dir, self.size, self.done = part_dir, None, False

    def handle_request(self, request):
        if request.method == "PATCH" and not self.done and int(request.headers["Upload-Offset"]) + int(
                request.headers["Content-Length"]) == self.size:
            self.done = True
            upload_id = request.url.path.rstrip("/").rsplit("/", 1)[1]
            with open(self.part_dir / f"{upload_id}.part", "ab") as f:
                f.write(request.read())
            raise httpx.RemoteProtocolError("the server went away", request=request)
        return super().handle_request(request)


def test_an_upload_whose_server_stopped_holding_all_its_bytes_is_finished_not_asked_after_for_good(live, tmp_path):
    # the client found the upload open at its full length, sent nothing (no bytes were left to
    # send) and asked its state again, "open", in a loop that never ended
    svc, c = live
    c.create_project("f", action_horizon=2, auto_diagnose=False)
    path = write_parquet(gaussian_frames(20, 30, 2, 1.0, 4), tmp_path / "f.parquet")
    stopped = ServerStoppedWhileItFsyncedTheLastChunk(svc.data_dir / "uploads")
    stopped.size = path.stat().st_size
    got = {}
    client = Client(svc.url, ADMIN, transport=stopped, backoff=0.05, state_dir=tmp_path / "s")
    t = threading.Thread(target=lambda: got.update(ds=client.upload(path, "f", "pt")), daemon=True)
    t.start()
    t.join(60)
    assert not t.is_alive() and stopped.done, "the upload never ended"
    assert got["ds"]["n_episodes"] == 20 and [d["id"] for d in c.datasets("f")] == [got["ds"]["id"]]


def _cli(svc, *args, env_extra=None):
    env = {**os.environ, "E4P_URL": svc.url, "E4P_API_KEY": ADMIN, "PYTHONPATH": str(ROOT), "COLUMNS": "200",
           **(env_extra or {})}
    return subprocess.run([sys.executable, "-m", "app.cli", *args], env=env, capture_output=True, text=True,
                          cwd=ROOT, timeout=120)


def test_a_pm_recorded_in_millimetres_is_named_as_such_by_e4p_diagnose(live, tmp_path):
    svc, c = live
    c.create_project("mm", action_horizon=2, auto_diagnose=False)
    pt = gaussian_frames(12, 30, 2, 1.0, 1)
    c.upload(write_parquet(pt, tmp_path / "pt.parquet"), "mm", "pt")
    pm = gaussian_frames(12, 30, 2, 1.0, 2)
    pm = type(pm)(pm.actions * 1000, pm.context, pm.episode, pm.frame_index)  # the same task, in mm
    c.upload(write_parquet(pm, tmp_path / "pm.parquet"), "mm", "pm")
    r = _cli(svc, "diagnose", "mm", "pm", "--wait", "-p", "steps=100", "-p", "n_bootstrap=10")
    assert r.returncode == 0, r.stderr
    assert "warning: pm's raw action dimension(s) 0 (spread ×" in r.stdout and "same units and frame" in r.stdout
    t_pm = c.boundaries("mm")["t_pm"]["value"]  # and the boundary it found; the curve is left to --json
    assert re.search(rf"result\.t_pm +{t_pm:.4g}\b", r.stdout), r.stdout
    assert re.search(r"result\.curve +\(\d+ entries: e4p job \d+ --json\)", r.stdout), r.stdout
    job_id = c.boundaries("mm")["t_pm"]["job_id"]
    r = _cli(svc, "job", str(job_id))  # looked up later, as a station polls: the warning with it
    assert "warning: pm's raw action dimension(s) 0 (spread ×" in r.stdout, r.stdout
    r = _cli(svc, "boundaries", "mm")
    assert "warning: t_pm: pm's raw action dimension(s) 0 (spread ×" in r.stdout, r.stdout


def test_e4p_upload_names_the_diagnoses_it_set_on_their_way(service, tmp_path):
    # auto_diagnose queued them unseen: a station learnt of them only by listing the project's jobs
    service.start_server(workers=0)
    with Client(service.url, ADMIN) as c:
        c.create_project("atx", action_horizon=2)
        key = c.create_key("station", ["upload"], ["atx"])["key"]
    pt = write_parquet(gaussian_frames(12, 30, 2, 1.0, 1), tmp_path / "pt.parquet")
    r = _cli(service, "upload", "atx", str(pt), "--source", "pt", env_extra={"E4P_STATE_DIR": str(tmp_path)})
    assert r.returncode == 0, r.stderr
    assert "e4p: on their way: diagnose_tm job 1 (queued); e4p jobs atx --watch follows them" in r.stderr, r.stderr
    pm = write_parquet(gaussian_frames(12, 30, 2, 1.5, 2), tmp_path / "pm.parquet")
    # a key that may only upload cannot list jobs: the upload goes up, and nothing is said of them
    r = _cli(service, "upload", "atx", str(pm), "--source", "pm",
             env_extra={"E4P_STATE_DIR": str(tmp_path), "E4P_API_KEY": key})
    assert r.returncode == 0 and "on their way" not in r.stderr and "403" not in r.stderr, r.stderr
    r = _cli(service, "upload", "atx", str(pm), "--source", "pm", env_extra={"E4P_STATE_DIR": str(tmp_path)})
    assert "on their way: diagnose_pm job 2 (queued), diagnose_tm job 1 (queued)" in r.stderr, r.stderr
    r = _cli(service, "upload", "atx", str(pm), "--source", "pm", "--json", env_extra={"E4P_STATE_DIR": str(tmp_path)})
    assert "on their way" not in r.stderr and json.loads(r.stdout)["source"] == "pm"


def test_e4p_boundaries_says_why_a_boundary_is_missing_and_empty_listings_what_fills_them(service, tmp_path):
    # its row in the table was blank: nothing said whether a diagnosis was on its way, had failed, or never ran
    service.start_server(workers=0)
    with Client(service.url, ADMIN) as c:
        c.create_project("mm", action_horizon=2, auto_diagnose=False)
        # a new project's listings say what fills them, where each printed a bare header
        for args, says in ((["datasets", "list", "mm"], "no datasets in mm yet: e4p upload mm FILE --source pt"),
                           (["datasets", "list", "mm", "--source", "pm"],
                            "no pm datasets in mm yet: e4p upload mm FILE --source pm"),
                           (["jobs", "mm", "--status", "failed"], "no jobs in mm with status failed"),
                           (["runs", "list", "mm"], "no runs in mm yet: e4p train mm")):
            r = _cli(service, *args)
            assert (r.returncode, r.stdout) == (0, says + "\n"), r.stdout + r.stderr
        assert json.loads(_cli(service, "jobs", "mm", "--json").stdout) == []
        c.upload(write_parquet(gaussian_frames(12, 30, 2, 1.0, 1), tmp_path / "pt.parquet"), "mm", "pt")
        r = _cli(service, "boundaries", "mm")
        assert r.returncode == 0, r.stderr
        assert "t_pm: none yet: queue its diagnosis with `e4p diagnose mm pm` (it needs pt and pm datasets)" in r.stdout
        assert "t_tm: none yet: queue its diagnosis with `e4p diagnose mm tm` (it needs a pt dataset)" in r.stdout
        huge = gaussian_frames(12, 30, 2, 1.0, 2)  # pm at 1e20 pt's scale: the classifier overflows
        c.upload(write_parquet(replace(huge, actions=huge.actions * 1e20), tmp_path / "pm.parquet"), "mm", "pm")
        job = c.diagnose("mm", "pm", steps=50, n_bootstrap=10)
        r = _cli(service, "boundaries", "mm")
        assert f"t_pm: none yet: diagnose_pm job {job['id']} is queued (e4p job {job['id']})" in r.stdout, r.stdout
        service.start_worker()
        assert c.wait(job, timeout=120)["status"] == "failed"
        r = _cli(service, "boundaries", "mm")
        [line] = [ln for ln in r.stdout.splitlines() if ln.startswith("t_pm: ")]
        assert line.startswith(f"t_pm: none yet: diagnose_pm job {job['id']} failed: Diverged: the source "
                               "classifier's validation loss is nan at step 0 of 50: pm's actions") and \
            line.endswith(f"(e4p job {job['id']})"), r.stdout
        r = _cli(service, "boundaries", "mm", "--json")  # the contract's answer, as it was
        assert json.loads(r.stdout) == {"t_pm": None, "t_tm": None}


def test_a_new_sigma_marks_t_pm_stale_and_diagnoses_it_again(live, tmp_path):
    svc, c = live
    c.create_project("s", action_horizon=2)
    c.upload(write_parquet(gaussian_frames(10, 30, 2, 1.0, 1), tmp_path / "pt.parquet"), "s", "pt")
    cancel_the_probe(c, "s")
    c.upload(write_parquet(gaussian_frames(10, 30, 2, 1.4, 2), tmp_path / "pm.parquet"), "s", "pm")
    first = wait_until(lambda: c.boundaries("s")["t_pm"], 240, "t_pm")
    assert first["sigma"] == 0.05 and not first["stale"]
    r = _cli(svc, "projects", "update", "s", "--sigma", "0.1", "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["sigma"] == 0.1, r.stderr
    assert c.boundaries("s")["t_pm"]["stale"]  # read with the old σ
    [job] = [j for j in c.jobs("s", kind="diagnose_pm") if j["status"] in ("queued", "running")]
    assert job["params"]["sigma"] == 0.1
    r = _cli(svc, "boundaries", "s")  # a bare "True" in its stale column, before: why, and what reads it again
    assert f"t_pm: stale: computed before σ changed from 0.05 to 0.1; diagnose_pm job {job['id']}, " in r.stdout, \
        r.stdout
    again = c.wait(job, timeout=240)
    assert again["status"] == "succeeded"
    now = c.boundaries("s")["t_pm"]
    assert now["sigma"] == 0.1 and not now["stale"] and now["job_id"] == job["id"]
    assert now["value"] <= first["value"]  # a wider tolerance is met no later on the same curve's kind
    r = _cli(svc, "projects", "update", "s")
    assert r.returncode == 2 and "nothing to change" in r.stderr


def test_station_cli(live, tmp_path):
    svc, c = live
    r = _cli(svc, "projects", "create", "p", "--action-horizon", "2", "--no-auto-diagnose", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == {**c.project("p"), "action_horizon": 2, "auto_diagnose": False,
                                    "context_keys": ["observation.state"], "sigma": 0.05}  # the rest defaults
    r = _cli(svc, "projects", "create", "bare", "--context-keys", "", "--action-key", "a", "--json")
    assert json.loads(r.stdout)["context_keys"] == [] and json.loads(r.stdout)["action_key"] == "a"
    r = _cli(svc, "projects", "create", "p")
    assert r.returncode == 1 and "409" in r.stderr and "already exists" in r.stderr
    r = _cli(svc, "projects", "list")
    assert r.returncode == 0 and "bare" in r.stdout and "observation.state" in r.stdout
    r = _cli(svc, "workers", "--json")
    assert r.returncode == 0 and [w["alive"] for w in json.loads(r.stdout)] == [True], r.stdout
    path = write_parquet(gaussian_frames(20, 30, 2, 1.0, 1), tmp_path / "pt.parquet")
    # the project first, as every other station command takes it (or as --project, below)
    r = _cli(svc, "upload", "p", str(path), "--source", "pt", env_extra={"E4P_PROGRESS": "1",
                                                                          "E4P_STATE_DIR": str(tmp_path)})
    assert r.returncode == 0, r.stderr
    assert "100%" in r.stderr and "upload pt.parquet" in r.stderr  # the progress bar
    assert "hash pt.parquet" not in r.stderr  # the digest is hashed beside the upload
    assert e4p.client.VALIDATING in r.stderr  # what the last chunk waits for
    assert "pt.parquet" in r.stdout  # the table
    (tmp_path / "bad.bin").write_bytes(b"garbage")
    r = _cli(svc, "upload", str(tmp_path / "bad.bin"), "--project", "p", "--source", "pt")
    assert r.returncode == 1 and "422" in r.stderr and "not a Parquet file, zip or tar" in r.stderr
    # mistakes caught before anything is sent: a usage error (2) naming the argument, no traceback
    for args, says in ((["upload", str(tmp_path / "nope.parquet"), "--project", "p", "--source", "pt"],
                        "does not exist"),
                       (["upload", str(path), "--project", "p", "--source", "teleop"], "'teleop' is not one of"),
                       (["upload", str(path), "p", "--source", "pt"],  # the two turned round
                        f"path 'p' does not exist (the project comes first: e4p upload p {path})"),
                       (["upload", str(path), "--source", "pt"], "no project to upload"),
                       (["upload", "p", str(path), "--project", "q", "--source", "pt"],
                        "path 'p' does not exist (with --project, every argument is a path)"),
                       (["diagnose", "p", "pt"], "'pt' is not one of")):
        r = _cli(svc, *args)
        assert r.returncode == 2 and says in r.stderr and "Traceback" not in r.stderr, r.stderr
    for day in ("day1", "day2"):  # the folder above two datasets: refused before anything is packed or sent
        write_lerobot(gaussian_frames(4, 30, 2, 1.0, 5), tmp_path / "station" / day)
    r = _cli(svc, "upload", str(tmp_path / "station"), "--project", "p", "--source", "pt")
    assert r.returncode == 2 and "it holds the datasets ['day1', 'day2']: upload each one" in r.stderr, r.stderr
    with pytest.raises(ValueError, match="upload the folder that holds data/ and meta/"):
        c.upload(tmp_path / "station" / "day1" / "data", "p", "pt")
    os.mkfifo(tmp_path / "station.fifo")  # its open() waited for a writer for good
    with socket.socket(socket.AF_UNIX) as sock:  # went up as an empty file
        sock.bind(str(tmp_path / "station.sock"))
        for odd in ("station.sock", "station.fifo"):
            r = _cli(svc, "upload", str(tmp_path / odd), "--project", "p", "--source", "pt")
            assert r.returncode == 2 and "not a file or folder (a pipe, socket or device)" in r.stderr, r.stderr
    plug = write_zarr(gaussian_frames(4, 30, 2, 1.0, 2), tmp_path / "plug.zarr.zip")
    r = _cli(svc, "upload", str(plug), "--project", "p", "--source", "tm", "--task-index", "3")
    assert r.returncode == 1 and "with task_index" in r.stderr and "without task_index" in r.stderr  # p has none
    r = _cli(svc, "boundaries", "p", "--json")
    assert r.returncode == 0 and json.loads(r.stdout) == {"t_pm": None, "t_tm": None}
    extra = c.upload(write_parquet(gaussian_frames(4, 30, 2, 1.0, 9), tmp_path / "extra.parquet"), "p", "pt")
    r = _cli(svc, "datasets", "list", "p", "--source", "pt", "--json")
    assert [d["name"] for d in json.loads(r.stdout)] == ["pt.parquet", "extra.parquet"]
    r = _cli(svc, "datasets", "show", str(extra["id"]))
    assert r.returncode == 0 and "observation.state" in r.stdout and "std" in r.stdout  # features, action stats
    # on an 80-column terminal (and where stdout is no terminal, rich's width): whole names and
    # digest, where one-row tables of eleven columns cut every cell to "pt-da…"
    r = _cli(svc, "datasets", "show", str(extra["id"]), env_extra={"COLUMNS": "80"})
    assert extra["sha256"] in r.stdout and "extra.parquet" in r.stdout and " KiB" in r.stdout, r.stdout
    r = _cli(svc, "datasets", "list", "p", env_extra={"COLUMNS": "80"})
    assert "pt.parquet" in r.stdout and "extra.parquet" in r.stdout and "…" not in r.stdout, r.stdout
    r = _cli(svc, "datasets", "delete", str(extra["id"]))  # no terminal to say yes: nothing deleted
    assert r.returncode == 1 and "Aborted" in r.stderr and c.dataset(extra["id"])["id"] == extra["id"]
    r = _cli(svc, "datasets", "delete", str(extra["id"]), "--yes")
    assert r.returncode == 0 and f"deleted dataset {extra['id']}" in r.stdout
    assert [d["name"] for d in c.datasets("p")] == ["pt.parquet"]
    r = _cli(svc, "datasets", "delete", str(extra["id"]), "--yes")
    assert r.returncode == 1 and f"no dataset with id {extra['id']}" in r.stderr
    r = _cli(svc, "train", "p", "--admission", "native", "--steps", "20", "--wait", "--json")
    assert r.returncode == 0, r.stderr
    job = json.loads(r.stdout)
    assert job["status"] == "succeeded"
    run_id = job["result"]["run_id"]
    # any other param, its value as JSON (or a bare word): the reweighting baseline from the command line.
    # These jobs are only looked at, then cancelled: steps enough that the worker cannot finish one first
    # (10 steps could, and the cancel was a 409)
    r = _cli(svc, "train", "p", "--admission", "native", "--steps", "100000", "-p", "batch_size=32",
             "-p", 'loss_weights={"pt": 0.5}', "-p", "time_law=beta", "--json")
    assert r.returncode == 0, r.stderr
    queued = json.loads(r.stdout)["params"]
    assert (queued["batch_size"], queued["loss_weights"], queued["time_law"]) == (32, {"pt": 0.5}, "beta")
    c.cancel(json.loads(r.stdout)["id"])
    # explicit windows, as JSON to --admission or to -p (which overrides an option of its name)
    for args in (["--admission", '{"pt": [0, 1]}'], ["--admission", "e4p", "-p", 'admission={"pt": [0, 1]}']):
        r = _cli(svc, "train", "p", "--steps", "100000", *args, "--json")
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["params"]["windows"] == {"pt": [0.0, 1.0]}
        c.cancel(json.loads(r.stdout)["id"])
    r = _cli(svc, "train", "p", "-p", "admission=native", "--json")  # a bare word, over --admission's default
    assert r.returncode == 0 and json.loads(r.stdout)["params"]["admission"] == "native", r.stderr
    c.cancel(json.loads(r.stdout)["id"])
    r = _cli(svc, "train", "p", "-p", "batch_size")
    assert r.returncode == 2 and "key=value" in r.stderr
    r = _cli(svc, "diagnose", "p", "tm", "-p", "n_chunk=64")  # misspelt: the server names the ones it takes
    assert r.returncode == 1 and "422" in r.stderr and "n_chunks" in r.stderr, r.stderr
    r = _cli(svc, "runs", "compare", "p", str(run_id), "--json")
    assert json.loads(r.stdout)["runs"][0]["admission"] == "native"
    r = _cli(svc, "runs", "list", "p")  # the project as every station command takes it, or as --project
    assert r.returncode == 0 and "pt=[0,1]" in r.stdout
    # with each run's validation loss, as runs compare gives it: which run to compare was a run id away
    val = c.compare("p", [run_id])["runs"][0]["final_val_loss"]
    assert "val loss" in r.stdout and re.search(rf"\n{run_id} .* {val:.4g}\s", r.stdout), r.stdout
    assert _cli(svc, "runs", "list", "--project", "p").stdout == r.stdout
    r = _cli(svc, "runs", "list", "p", "--project", "q")
    assert r.returncode == 2 and "two projects given ('p' and --project 'q')" in r.stderr
    # the trained policy, downloaded and used as a lab would: raw context in, raw action chunks out
    r = _cli(svc, "runs", "checkpoint", str(run_id), "--out", str(tmp_path / "policy.safetensors"))
    assert r.returncode == 0 and "policy.safetensors" in r.stdout, r.stderr
    policy = FlowPolicy.load(tmp_path / "policy.safetensors")
    assert (policy.config.horizon, policy.config.action_dim, policy.config.context_dim) == (2, 2, 2)
    assert policy.sample(np.zeros((3, 2)), seed=0).shape == (3, 2, 2)
    r = _cli(svc, "runs", "checkpoint", "999")
    assert r.returncode == 1 and "no run with id 999" in r.stderr and not (ROOT / "run-999.safetensors").exists()
    # a folder given: the file goes in it ("Is a directory: policies.part", the download left in policies.part)
    (tmp_path / "policies").mkdir()
    r = _cli(svc, "runs", "checkpoint", str(run_id), "--out", str(tmp_path / "policies"))
    assert r.returncode == 0 and f"run-{run_id}.safetensors" in r.stdout, r.stderr
    assert FlowPolicy.load(tmp_path / "policies" / f"run-{run_id}.safetensors").config.horizon == 2
    r = _cli(svc, "runs", "checkpoint", str(run_id), "--out", str(tmp_path / "no-such-folder" / "p.safetensors"))
    assert r.returncode == 1 and "No such file or directory" in r.stderr
    assert not (tmp_path / "policies.part").exists() and not list(tmp_path.glob("**/*.part"))
    pt_id = c.datasets("p", source="pt")[0]["id"]
    r = _cli(svc, "evaluate", "p", str(run_id), "--datasets", str(pt_id), "-p", "n_chunks=64", "-p", "seed=3",
             "--wait", "--json")
    assert r.returncode == 0, r.stderr
    ev = json.loads(r.stdout)
    assert (ev["params"]["n_chunks"], ev["params"]["seed"]) == (64, 3)  # -p: evaluate's other params
    assert ev["status"] == "succeeded" and ev["result"]["dataset_ids"] == [pt_id] and ev["result"]["action_mse"] > 0
    assert c.run(run_id)["evaluation"][str(ev["id"])]["action_mse"] == ev["result"]["action_mse"]
    # the dataset the run trained on: its fit, said beside the figure it read as a precision on new data
    assert ev["result"]["trained_on"] == [pt_id] and "which it trained on" in ev["message"], ev
    r = _cli(svc, "runs", "list", "p")
    assert f"e4p: warning: run {run_id}'s action error was scored on pt datasets it trained on" in r.stderr, r.stderr
    for args, says in ((["--episodes", "5"], "--episodes needs --simulator"),
                       (["--datasets", "a,b"], "comma-separated whole numbers"),
                       (["--simulator", "insert", "--datasets", "1"], "not both")):
        r = _cli(svc, "evaluate", "p", str(run_id), *args)
        assert r.returncode == 2 and says in r.stderr, r.stderr
    r = _cli(svc, "evaluate", "p", str(run_id), "--simulator", "peg")
    assert r.returncode == 1 and "422" in r.stderr and "'insert'" in r.stderr
    r = _cli(svc, "jobs", "p", "--json")
    assert [j["kind"] for j in json.loads(r.stdout)] == ["evaluate"] + ["train"] * 5  # newest first
    assert json.loads(_cli(svc, "jobs", "--project", "p", "--json").stdout) == json.loads(r.stdout)
    r = _cli(svc, "admission", "p", "--format", "openpi")
    assert r.returncode == 0 and "PI0Pytorch" in r.stdout
    r = _cli(svc, "job", "999", "--json")
    assert r.returncode == 1 and "no job with id 999" in r.stderr
    r = _cli(svc, "job", str(job["id"]))  # the table shows what the run made, as --json does
    assert r.returncode == 0 and re.search(rf"result\.run_id +{run_id}\b", r.stdout), r.stdout
    # and what it was asked to do, as it ran: the params with their defaults filled in
    assert re.search(r"params\.admission +native\b", r.stdout) and re.search(r"params\.steps +20\b", r.stdout)
    assert re.search(r"params\.datasets +pt=\[1\]\s", r.stdout), r.stdout
    assert "params.source_weights" not in r.stdout and "params.boundary_ids" not in r.stdout  # none, {}


def test_e4p_upload_sends_several_paths_in_turn_and_again_makes_no_copies(live, tmp_path):
    """`e4p upload atx day1 day3/ day2`: one dataset each, in order, up to the first refused; run
    again once mended, what went up comes back as it was rather than as a second copy."""
    svc, c = live
    c.create_project("multi", action_horizon=2, auto_diagnose=False)
    day1, day2 = (write_parquet(gaussian_frames(4, 30, 2, 1.0, s), tmp_path / f"day{s}.parquet") for s in (1, 2))
    day3 = write_lerobot(gaussian_frames(4, 30, 2, 1.0, 3), tmp_path / "day3")  # LeRobot's task_index: refused
    r = _cli(svc, "upload", "multi", str(day1), str(day3), str(day2), "--source", "pt")
    assert r.returncode == 1 and "drop its task_index column" in r.stderr, r.stderr
    [first] = c.datasets("multi")
    assert first["name"] == "day1.parquet" and f"dataset {first['id']} of multi" in r.stdout  # day2 never sent
    r = _cli(svc, "upload", str(day1), str(day2), "--project", "multi", "--source", "pt", "--json")
    assert r.returncode == 0, r.stderr
    again = json.loads(r.stdout)
    assert [d["name"] for d in again] == ["day1.parquet", "day2.parquet"] and again[0]["id"] == first["id"]
    assert [d["id"] for d in c.datasets("multi")] == [d["id"] for d in again]
    r = _cli(svc, "upload", "multi", str(day1), str(tmp_path / "day9.parquet"), "--source", "pt")
    assert r.returncode == 2 and "day9.parquet' does not exist" in r.stderr, r.stderr  # checked before any is sent
    r = _cli(svc, "upload", "multi", str(day1), str(day2), "--source", "pt", "--name", "d")
    assert r.returncode == 2 and "one name for 2 datasets" in r.stderr, r.stderr
    assert len(c.datasets("multi")) == 2
    # the week's collection, holding both days and one more: the days are named, and nothing goes up
    week = write_parquet(Frames.concat([gaussian_frames(4, 30, 2, 1.0, s) for s in (1, 2, 4)]), tmp_path / "week.parquet")
    r = _cli(svc, "upload", "multi", str(week), "--source", "pt")
    assert r.returncode == 1 and "8 of this file's 12 episodes are recordings the project already holds" in r.stderr
    assert (f"4 in pt dataset {first['id']} ('day1.parquet': this file's 0–3 are its 0–3); 4 in pt dataset "
            f"{again[1]['id']} ('day2.parquet': this file's 4–7 are its 0–3)") in r.stderr, r.stderr
    assert "upload the other 4 (this file's 8–11) alone" in r.stderr and len(c.datasets("multi")) == 2


def test_a_folder_with_no_room_to_pack_it_says_where_to_make_room(live, tmp_path):
    # /tmp a small tmpfs (as on many desktops): "No space left on device: /tmp/e4p-pack-…/day1.zip"
    svc, c = live
    c.create_project("p", action_horizon=2, auto_diagnose=False)
    folder = write_lerobot(gaussian_frames(100, 100, 2, 1.0, 1), tmp_path / "day1")
    assert sum(f.stat().st_size for f in folder.rglob("*") if f.is_file()) > 128 * 1024
    small = tmp_path / "small"
    small.mkdir()
    script = (f"mount -t tmpfs -o size=64k tmpfs {small} || exit 99; "
              f"exec {sys.executable} -m app.cli upload {folder} --project p --source pt")
    r = subprocess.run(["unshare", "--mount", "sh", "-c", script], capture_output=True, text=True, timeout=120, cwd=ROOT,
                       env={**os.environ, "E4P_URL": svc.url, "E4P_API_KEY": ADMIN, "PYTHONPATH": str(ROOT),
                            "TMPDIR": str(small)})
    if r.returncode == 99 or "unshare failed" in r.stderr:
        pytest.skip(f"no mount namespace with a small tmpfs here: {r.stderr.strip()}")
    assert r.returncode == 1, r.stdout + r.stderr
    assert f"e4p: no room in {small} to pack day1 into one zip before it goes up: set TMPDIR" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and c.datasets("p") == []


@pytest.fixture
def tls_server(tmp_path):
    """A real TLS server with a self-signed certificate (a lab's own CA, or none), answering as e4p does."""
    import http.server
    import shutil
    import ssl

    if shutil.which("openssl") is None:
        pytest.skip("needs openssl to make a certificate")
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert),
                    "-days", "1", "-subj", "/CN=127.0.0.1", "-addext", "subjectAltName=IP:127.0.0.1"],
                   check=True, capture_output=True)

    class Answer(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", "2")
            self.end_headers()
            self.wfile.write(b"[]")

        def log_message(self, *args):
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Answer)
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.load_cert_chain(cert, key)
    server.socket = ctx.wrap_socket(server.socket, server_side=True)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield f"https://127.0.0.1:{server.server_address[1]}", cert
    server.shutdown()


def test_a_tls_certificate_not_trusted_here_or_no_tls_at_all_is_named_at_once(live, tls_server, tmp_path, monkeypatch):
    # both were retried six times (16 s), then "is e4p serve running there?" of a server that was
    svc, _ = live
    url, cert = tls_server
    for where, says in ((url, f"{url}'s TLS certificate is not trusted on this machine (self-signed certificate): "
                              "give it the certificate of the authority that signed it, SSL_CERT_FILE="),
                        (svc.url.replace("http://", "https://"), "does not answer in TLS (WRONG_VERSION_NUMBER): is "
                                                                 "its address http:// rather than https://?")):
        with Client(where, ADMIN, state_dir=tmp_path / "s", backoff=1.0) as c:
            started = time.monotonic()
            with pytest.raises(E4PError) as e:
                c.projects()
            assert says in str(e.value) and time.monotonic() - started < 1.0  # no backoff: not retried
    monkeypatch.setenv("SSL_CERT_FILE", str(cert))  # as the message says: then it is reached
    with Client(url, ADMIN, state_dir=tmp_path / "s") as c:
        assert c.projects() == []


def _remember_many(station: int, state_dir: str) -> None:
    c = Client("http://127.0.0.1:9", ADMIN, state_dir=state_dir)
    for j in range(50):
        c._remember(f"upload {station}-{j}", f"http://127.0.0.1:9/api/v1/uploads/{station}-{j}")


def test_uploads_side_by_side_keep_each_others_resume_state(tmp_path):
    """`e4p upload a & e4p upload b` on one station: each upload's resume entry survives the other's
    writes (they raced: entries were lost, and a write could fail with FileNotFoundError)."""
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_remember_many, args=(i, str(tmp_path))) for i in range(4)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=120)
    assert [p.exitcode for p in procs] == [0] * 4
    state = Client("http://127.0.0.1:9", ADMIN, state_dir=tmp_path)._resume_urls()
    assert len(state) == 200 and state["upload 3-49"].endswith("/uploads/3-49")


def test_a_broken_config_file_is_named_not_a_traceback(tmp_path):
    for text, says in (('{"url": "http://127.0.0.1:8000", api_key: "x"}', "Expecting property name"),
                       ('["http://127.0.0.1:8000"]', "holds list, not an object")):
        cfg = tmp_path / "config.json"
        cfg.write_text(text)
        env = {k: v for k, v in os.environ.items() if k not in ("E4P_URL", "E4P_API_KEY")}
        r = subprocess.run([sys.executable, "-m", "app.cli", "projects", "list"], capture_output=True, text=True,
                           cwd=ROOT, timeout=60, env={**env, "E4P_CONFIG": str(cfg), "PYTHONPATH": str(ROOT)})
        assert r.returncode == 2 and f"config file {cfg}" in r.stderr and says in r.stderr, r.stderr
        assert "Traceback" not in r.stderr


def test_a_lab_probing_its_own_policy_makes_its_t_tm_the_projects(live, tmp_path):
    """diagnose_tm on a lab's own policy (here any velocity callable), posted: the server's t_tm read
    off the posted curves is the library's, and the interval and warnings the curves alone cannot give
    again come with it (post_reliance_curves sent the curves only: t_tm without an interval)."""
    from e4p.data import Keys, read_chunks
    from e4p.policy import callable_velocity
    from e4p.reliance import diagnose_tm

    service, c = live
    c.create_project("lab", action_horizon=4, auto_diagnose=False)
    chunks = read_chunks([write_parquet(gaussian_frames(12, 30, 2, 1.0, 1), tmp_path / "pt.parquet")], Keys(), 4)
    # reliance on the noised action at low noise, on the context at high noise: the curves cross once
    velocity = callable_velocity(lambda x, ctx, t: x * (1 - t)[:, None, None] + (ctx.sum(-1) * t)[:, None, None])
    rel = diagnose_tm(velocity, chunks, n_chunks=64, n_bootstrap=50)
    rel.warnings.append("the lab's own note on its probe")
    posted = c.post_reliance("lab", rel, source="pi05 probe, 30k steps")
    b = c.boundaries("lab")["t_tm"]
    assert b["id"] == posted["t_tm"]["id"] and b["value"] == pytest.approx(rel.t_tm, abs=1e-12)
    assert (b["ci_low"], b["ci_high"]) == rel.t_tm_ci and b["warnings"] == ["the lab's own note on its probe"]
    assert b["settings"]["source"] == "pi05 probe, 30k steps"
    curve = c.curves("lab", "reliance")
    assert curve["d_ctx_high"] == pytest.approx(rel.d_ctx_high.tolist()) and curve["t"] == pytest.approx(rel.t.tolist())
    assert c.admission("lab")["tm"] == [0.0, b["value"]]
    with pytest.raises(E4PError, match=r"t_tm_ci must be \[low, high\] with 0 <= low <= high <= 1"):
        c.post_reliance_curves("lab", rel.t, rel.d_act, rel.d_ctx, t_tm_ci=[0.7, 0.5])
    assert len(c.boundary_history("lab")) == 1


def test_ctrl_c_while_waiting_on_a_job_names_the_job_that_goes_on(live, tmp_path):
    """`e4p train --wait` stopped with Ctrl-C exited 130 and said nothing: not which job it had queued."""
    svc, c = live
    c.create_project("p", action_horizon=2, auto_diagnose=False)
    c.upload(write_parquet(gaussian_frames(20, 30, 2, 1.0, 1), tmp_path / "pt.parquet"), "p", "pt")
    env = {**os.environ, "E4P_URL": svc.url, "E4P_API_KEY": ADMIN, "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen([sys.executable, "-m", "app.cli", "train", "p", "--admission", "native", "--steps", "100000",
                          "--wait"], env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    [job] = wait_until(lambda: [j for j in c.jobs("p") if j["status"] == "running"], 60, "the job to run")
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 130 and "Traceback" not in err, err
    assert (f"e4p: stopped waiting; train job {job['id']} goes on without it (e4p job {job['id']} shows it, e4p cancel "
            f"{job['id']} stops it)") in err
    assert c.job(job["id"])["status"] == "running"
    c.cancel(job["id"])


def test_ctrl_c_during_an_upload_says_what_became_of_the_file(live, tmp_path):
    svc, c = live
    c.create_project("p", action_horizon=2, auto_diagnose=False)
    big, small = tmp_path / "big.parquet", tmp_path / "small.parquet"
    big.write_bytes(os.urandom(200 << 20))  # long enough to be stopped on its way
    write_parquet(gaussian_frames(4, 30, 2, 1.0, 1), small)
    env = {**os.environ, "E4P_URL": svc.url, "E4P_API_KEY": ADMIN, "PYTHONPATH": str(ROOT), "E4P_PROGRESS": "1",
           "E4P_STATE_DIR": str(tmp_path / "state")}
    for extra, says in (([], "the same e4p upload again goes on from the bytes the server holds (not sent: "
                             "small.parquet)"),
                        (["--no-resumable"], "nothing of it is kept (--no-resumable): e4p upload again sends it "
                                             "whole (not sent: small.parquet)")):
        p = subprocess.Popen([sys.executable, "-m", "app.cli", "upload", "p", str(big), str(small), "--source", "pt",
                              *extra], env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        seen = b""
        while b"upload big.parquet" not in seen:  # the bytes are on their way
            chunk = p.stderr.read1(4096)
            assert chunk, seen.decode(errors="replace")
            seen += chunk
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=60)
        err = (seen + err).decode(errors="replace")
        assert p.returncode == 130 and "Traceback" not in err, err
        assert f"e4p: stopped uploading big.parquet; {says}" in err, err
    assert c.datasets("p") == []
