"""auto_diagnose: uploads queue diagnoses (one per kind at a time) and mark t_tm stale."""

from e4p.data import write_parquet

from ..helpers import gaussian_frames


def _upload(api, tmp_path, source, seed):
    body = write_parquet(gaussian_frames(4, 20, 2, 1.0, seed), tmp_path / f"{source}{seed}.parquet").read_bytes()
    r = api.post("/projects/p/datasets", params={"source": source}, content=body)
    assert r.status_code == 201, r.text


def _queued(api):
    return sorted(j["kind"] for j in api.get("/jobs", params={"project": "p", "status": "queued"}).json())


def test_uploads_queue_coalesced_diagnoses_and_mark_t_tm_stale(api, tmp_path):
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


def test_auto_diagnose_off_queues_nothing(api, tmp_path):
    api.post("/projects", json={"name": "p", "action_horizon": 2, "auto_diagnose": False})
    _upload(api, tmp_path, "pt", 1)
    _upload(api, tmp_path, "pm", 2)
    assert _queued(api) == []


def test_deleting_a_dataset_marks_the_boundaries_it_fed_stale_and_diagnoses_again(api, tmp_path):
    from sqlalchemy import delete

    from app.db import get_database
    from app.models import Boundary, Job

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
    assert api.delete(f"/datasets/{pt1}").status_code == 204  # both read it; no pt is left to diagnose with
    b = api.get("/projects/p/boundaries").json()
    assert (b["t_pm"]["stale"], b["t_tm"]["stale"]) == (True, True)
    assert _queued(api) == ["diagnose_pm"]  # the one already waiting; none for t_tm without pt data
