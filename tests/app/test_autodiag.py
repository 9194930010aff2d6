"""auto_diagnose: uploads queue diagnoses (one per kind at a time) and mark stale the boundaries they change."""

import pytest
from sqlalchemy import delete, update

from app.db import get_database
from app.models import Boundary, Job
from e4p.data import write_parquet

from ..helpers import gaussian_frames


def _upload(api, tmp_path, source, seed):
    body = write_parquet(gaussian_frames(4, 20, 2, 1.0, seed), tmp_path / f"{source}{seed}.parquet").read_bytes()
    r = api.post("/projects/p/datasets", params={"source": source}, content=body)
    assert r.status_code == 201, r.text


def _queued(api):
    return sorted(j["kind"] for j in api.get("/jobs", params={"project": "p", "status": "queued"}).json())


def test_uploads_queue_coalesced_diagnoses_and_mark_the_boundaries_stale(api, tmp_path):
    api.post("/projects", json={"name": "p", "action_horizon": 2})
    _upload(api, tmp_path, "pm", 1)
    assert _queued(api) == []  # pm before any pt: nothing to compare it with yet
    _upload(api, tmp_path, "pt", 2)
    assert _queued(api) == ["diagnose_pm", "diagnose_tm"]
    curves = {"t": [0, 0.5, 1], "d_act": [1, 0.5, 0], "d_ctx": [0, 0.4, 1]}
    assert api.post("/projects/p/curves", json=curves).status_code == 201
    assert api.get("/projects/p/boundaries").json()["t_tm"]["stale"] is False
    _upload(api, tmp_path, "tm", 3)
    _upload(api, tmp_path, "pm", 4)
    _upload(api, tmp_path, "pt", 5)
    assert _queued(api) == ["diagnose_pm", "diagnose_tm"]  # still one of each
    assert api.get("/projects/p/boundaries").json()["t_tm"]["stale"] is True
    job = api.get("/jobs", params={"project": "p", "kind": "diagnose_pm"}).json()[0]
    assert job["params"]["pm_dataset_ids"] is None  # resolved when it runs: it covers later uploads
    r = api.get("/jobs", params={"project": "p", "kind": "diagnose-pm"})  # misspelt: not an empty list
    assert r.status_code == 422 and "'diagnose_pm'" in r.json()["detail"] and "'train'" in r.json()["detail"]


@pytest.mark.parametrize("backend", ["api", "pg_api"])  # the twin is looked up FOR UPDATE SKIP LOCKED
def test_a_diagnosis_asked_for_while_the_same_one_waits_is_that_one(backend, request, tmp_path):
    # the README's flow: the uploads queue diagnose_pm, then `e4p diagnose atx pm --wait` queued a
    # second, which read the same data again (a probe policy trained twice, for t_tm)
    api = request.getfixturevalue(backend)
    api.post("/projects", json={"name": "p", "action_horizon": 2})
    _upload(api, tmp_path, "pt", 1)
    _upload(api, tmp_path, "pm", 2)
    auto = {j["kind"]: j for j in api.get("/jobs", params={"project": "p"}).json()}
    for kind in ("diagnose_pm", "diagnose_tm"):
        r = api.post("/projects/p/jobs", json={"kind": kind})
        assert r.status_code == 200 and r.json()["id"] == auto[kind]["id"], r.text
        assert r.json()["params"]["auto"] is False  # asked for by name: it runs even where it would repeat
    assert _queued(api) == ["diagnose_pm", "diagnose_tm"]
    # another diagnosis (other params, priority or attempts) is a job of its own, as is one asked for
    # while the first has started (it may have read the data before this request)
    for body in ({"kind": "diagnose_pm", "params": {"n_bootstrap": 50}}, {"kind": "diagnose_pm", "priority": 5},
                 {"kind": "diagnose_pm", "max_attempts": 1}):
        assert api.post("/projects/p/jobs", json=body).status_code == 202, body
    with get_database(api.app_settings.db_url).write() as s:
        s.execute(update(Job).where(Job.id == auto["diagnose_tm"]["id"]).values(status="running"))
    r = api.post("/projects/p/jobs", json={"kind": "diagnose_tm"})
    assert r.status_code == 202 and r.json()["id"] != auto["diagnose_tm"]["id"]
    # a retry of a request under its Idempotency-Key gets the same answer back
    h = {"Idempotency-Key": "k1"}
    first = api.post("/projects/p/jobs", json={"kind": "diagnose_pm"}, headers=h)
    again = api.post("/projects/p/jobs", json={"kind": "diagnose_pm"}, headers=h)
    answers = {(r.status_code, r.json()["id"]) for r in (first, again)}
    assert answers == {(200, auto["diagnose_pm"]["id"])}


def test_a_diagnosis_named_on_some_data_or_another_sigma_does_not_stand_in_for_the_auto_one(api, tmp_path):
    # a queued diagnose_pm of dataset 2 alone (or with the σ of before) kept every later upload, and
    # a new σ, from being diagnosed: any queued job of the kind counted as the auto-diagnosis
    api.post("/projects", json={"name": "p", "action_horizon": 2, "auto_diagnose": False})
    _upload(api, tmp_path, "pt", 1)
    _upload(api, tmp_path, "pm", 2)
    named = api.post("/projects/p/jobs", json={"kind": "diagnose_pm", "params": {"pm_dataset_ids": [2]}}).json()
    with get_database(api.app_settings.db_url).write() as s:
        s.add(Boundary(project_id=1, kind="t_pm", value=0.6, sigma=0.05, settings={},
                       dataset_ids={"pt": [1], "pm": [2]}))
    assert api.patch("/projects/p", json={"auto_diagnose": True}).status_code == 200
    _upload(api, tmp_path, "pm", 3)
    pm_jobs = api.get("/jobs", params={"project": "p", "kind": "diagnose_pm", "status": "queued"}).json()
    assert [j["params"]["pm_dataset_ids"] for j in pm_jobs] == [None, [2]]  # newest first: the upload's
    auto = pm_jobs[0]
    with get_database(api.app_settings.db_url).write() as s:
        s.execute(delete(Job).where(Job.id == auto["id"]))
        s.execute(update(Job).where(Job.id == named["id"]).values(params={**named["params"], "pm_dataset_ids": None}))
    # a new σ: the named job keeps the one it was queued with, so one with the new σ is queued beside it
    assert api.patch("/projects/p", json={"sigma": 0.1}).status_code == 200
    pm_jobs = api.get("/jobs", params={"project": "p", "kind": "diagnose_pm", "status": "queued"}).json()
    assert [(j["params"]["sigma"], j["params"]["auto"]) for j in pm_jobs] == [(0.1, True), (0.05, False)]


def test_a_pm_upload_queues_no_t_tm_and_a_tm_upload_one_only_while_there_is_none(api, tmp_path):
    # t_tm is read from a policy trained on pt alone: a pm upload changes nothing it reads, so a
    # station that cancelled the probe's training did not see it queued again by its pm upload
    api.post("/projects", json={"name": "p", "action_horizon": 2})
    _upload(api, tmp_path, "pt", 1)
    [tm] = api.get("/jobs", params={"project": "p", "kind": "diagnose_tm"}).json()
    assert api.post(f"/jobs/{tm['id']}/cancel").status_code == 200
    _upload(api, tmp_path, "pm", 2)
    assert _queued(api) == ["diagnose_pm"]
    _upload(api, tmp_path, "tm", 3)  # no t_tm to admit it with: it is diagnosed
    assert _queued(api) == ["diagnose_pm", "diagnose_tm"]
    curves = {"t": [0, 0.5, 1], "d_act": [1, 0.5, 0], "d_ctx": [0, 0.4, 1]}
    assert api.post("/projects/p/curves", json=curves).status_code == 201
    with get_database(api.app_settings.db_url).write() as s:
        s.execute(delete(Job).where(Job.kind == "diagnose_tm"))
    _upload(api, tmp_path, "tm", 4)  # with one: none (the tm data is not what t_tm reads)
    assert _queued(api) == ["diagnose_pm"]


def test_auto_diagnose_off_queues_nothing(api, tmp_path):
    api.post("/projects", json={"name": "p", "action_horizon": 2, "auto_diagnose": False})
    _upload(api, tmp_path, "pt", 1)
    _upload(api, tmp_path, "pm", 2)
    assert _queued(api) == []


def test_deleting_a_dataset_marks_the_boundaries_it_fed_stale_and_diagnoses_again(api, tmp_path):
    api.post("/projects", json={"name": "p", "action_horizon": 2})
    for source, seed in (("pt", 1), ("pt", 2), ("pm", 3)):
        _upload(api, tmp_path, source, seed)
    pt1, pt2, pm = (d["id"] for d in api.get("/projects/p/datasets").json())
    db = get_database(api.app_settings.db_url)
    with db.write() as s:  # the diagnoses as the worker records them, and no job waiting
        s.execute(delete(Job))
        s.add_all([Boundary(project_id=1, kind="t_pm", value=0.7, dataset_ids={"pt": [pt1, pt2], "pm": [pm]},
                            settings={}), Boundary(project_id=1, kind="t_tm", value=0.4, dataset_ids={"pt": [pt1]},
                                                   settings={})])
    assert api.delete(f"/datasets/{pt2}").status_code == 204  # t_pm read it, t_tm did not
    b = api.get("/projects/p/boundaries").json()
    assert (b["t_pm"]["stale"], b["t_tm"]["stale"]) == (True, False)
    assert _queued(api) == ["diagnose_pm"]
    (diag,) = api.get("/jobs", params={"project": "p", "status": "queued"}).json()
    # what changed and what reads it again, where "stale" alone left a station to work both out
    assert b["t_pm"]["stale_reason"] == (f"computed before pt dataset {pt2} was deleted; diagnose_pm job "
                                         f"{diag['id']}, queued, reads it again")
    assert b["t_tm"]["stale_reason"] is None
    assert api.delete(f"/datasets/{pt1}").status_code == 204  # both read it; no pt is left to diagnose with
    b = api.get("/projects/p/boundaries").json()
    assert (b["t_pm"]["stale"], b["t_tm"]["stale"]) == (True, True)
    assert _queued(api) == ["diagnose_pm"]  # the one already waiting; none for t_tm without pt data
    assert b["t_pm"]["stale_reason"].startswith(f"computed before pt datasets {pt1}, {pt2} were deleted; ")
    assert b["t_tm"]["stale_reason"] == (f"computed before pt dataset {pt1} was deleted; queue diagnose_tm to read "
                                         "it again")


def _recorded(api, **dataset_ids):
    """Both boundaries as the worker records them, from these datasets, and no job waiting."""
    with get_database(api.app_settings.db_url).write() as s:
        s.execute(delete(Job))
        s.add_all([Boundary(project_id=1, kind="t_pm", value=0.7, settings={},
                            dataset_ids={k: v for k, v in dataset_ids.items() if k in ("pt", "pm")}),
                   Boundary(project_id=1, kind="t_tm", value=0.4, settings={}, dataset_ids={"pt": dataset_ids["pt"]})])


def _stale(api):
    b = api.get("/projects/p/boundaries").json()
    return b["t_pm"]["stale"], b["t_tm"]["stale"]


@pytest.mark.parametrize("auto", [True, False])
def test_an_upload_marks_stale_only_the_boundaries_read_from_its_source(api, tmp_path, auto):
    """t_pm reads pt and pm, t_tm a policy trained on pt alone: a tm upload leaves t_tm as it is
    (it used to mark it stale and train the probe again, to the same t_tm), a pm upload leaves
    t_tm, a pt upload changes both. Stale whether or not the project auto-diagnoses."""
    api.post("/projects", json={"name": "p", "action_horizon": 2, "auto_diagnose": auto})
    _upload(api, tmp_path, "pt", 1)
    _upload(api, tmp_path, "pm", 2)
    _recorded(api, pt=[1], pm=[2])
    _upload(api, tmp_path, "tm", 3)
    assert _stale(api) == (False, False) and _queued(api) == []
    _upload(api, tmp_path, "pm", 4)
    assert _stale(api) == (True, False) and _queued(api) == (["diagnose_pm"] if auto else [])
    assert api.get("/projects/p/boundaries").json()["t_pm"]["stale_reason"].startswith(
        "computed before pm dataset 4 was uploaded; " + ("diagnose_pm job" if auto else "queue diagnose_pm"))
    _recorded(api, pt=[1], pm=[2, 4])
    _upload(api, tmp_path, "pt", 5)
    assert _stale(api) == (True, True) and _queued(api) == (["diagnose_pm", "diagnose_tm"] if auto else [])
    _upload(api, tmp_path, "pm", 6)
    b = api.get("/projects/p/boundaries").json()  # the tm upload (3) is not what either is read from
    assert b["t_pm"]["stale_reason"].startswith("computed before pt dataset 5 was uploaded and pm dataset 6 was "
                                                "uploaded; ")
    assert b["t_tm"]["stale_reason"].startswith("computed before pt dataset 5 was uploaded; ")


def test_a_boundary_read_with_another_sigma_says_so(api, tmp_path):
    api.post("/projects", json={"name": "p", "action_horizon": 2, "auto_diagnose": False})
    _upload(api, tmp_path, "pt", 1)
    _upload(api, tmp_path, "pm", 2)
    with get_database(api.app_settings.db_url).write() as s:
        s.add(Boundary(project_id=1, kind="t_pm", value=0.7, sigma=0.05, settings={},
                       dataset_ids={"pt": [1], "pm": [2]}))
    assert api.patch("/projects/p", json={"sigma": 0.1}).status_code == 200
    assert api.get("/projects/p/boundaries").json()["t_pm"]["stale_reason"] == (
        "computed before σ changed from 0.05 to 0.1; queue diagnose_pm to read it again")


def test_a_tm_upload_queues_diagnose_tm_while_the_project_has_no_t_tm(api, tmp_path):
    api.post("/projects", json={"name": "p", "action_horizon": 2})
    _upload(api, tmp_path, "pt", 1)
    with get_database(api.app_settings.db_url).write() as s:  # the pt upload's diagnose_tm, running
        s.execute(update(Job).where(Job.kind == "diagnose_tm").values(status="running"))
    _upload(api, tmp_path, "tm", 2)
    assert _queued(api) == []  # it will give the project its t_tm
    with get_database(api.app_settings.db_url).write() as s:
        s.execute(delete(Job))  # as if it had failed
    _upload(api, tmp_path, "tm", 3)
    assert _queued(api) == ["diagnose_tm"]
