"""Diagnosis and training job requests, boundaries from external curves, admission snippets."""

import ast
import inspect
import json
import re

import pytest

from e4p.data import write_parquet
from e4p.separability import diagnose_pm

from ..helpers import ROOT, gaussian_frames


@pytest.fixture
def project(api, tmp_path):
    api.post("/projects", json={"name": "p", "action_horizon": 2, "auto_diagnose": False})
    ids = {}
    for i, src in enumerate(["pt", "pm"]):
        body = write_parquet(gaussian_frames(6, 20, 2, 1.0 + i, seed=i), tmp_path / f"{src}.parquet").read_bytes()
        ids[src] = api.post("/projects/p/datasets", params={"source": src}, content=body).json()["id"]
    return ids


def _jobs(api):
    return api.get("/jobs", params={"project": "p"}).json()


@pytest.mark.parametrize("params,status,message", [
    ({"datasets": {"pt": [999]}}, 422, "dataset 999 does not exist"),
    ({"datasets": {"pt": ["pm"]}}, 422, "non-empty list of integer ids"),
    ({"admission": "native", "datasets": {"pt": "PM"}}, 422, "non-empty list"),
    ({"admission": {"pt": [0, 1], "pm": [0.5, 1.5]}}, 422, "must lie inside [0, 1]"),
    ({"admission": {"pt": [0, 1], "pm": [0.6, 0.6]}}, 422, "empty"),
    ({"admission": {"pt": [0, 1]}, "sources": ["pt", "pm"]}, 422, "exactly the trained sources ['pt', 'pm'], got "
     "['pt'] (leave params.sources and params.datasets out to train the sources the windows name)"),
    ({"admission": {"pt": [0, 1], "tm": [0, 0.3]}}, 422, "project 'p' has no tm dataset to train on"),
    ({"admission": {"pt": [0, 1], "xm": [0.9, 1]}}, 422, "admission windows name 'xm', which is not a source"),
    ({"sources": ["pt", "pq"]}, 422, "params.sources names 'pq', which is not a source: pt, pm or tm"),
    ({"sources": ["pt", "pt"]}, 422, "params.sources names 'pt' twice"),  # was queued
    ({"sources": ["pm"]}, 422, "params.sources must include 'pt'"),
    ({"sources": "pt"}, 422, "params.sources must be a non-empty list of sources (pt, pm, tm), got 'pt'"),
    ({"admission": "e4p"}, 409, "has no t_pm yet"),
    ({"admission": "sideways"}, 422, "must be 'e4p', 'native', 'opposite'"),
    ({"admission": "native", "source_weights": {"tm": 1}}, 422, "source_weights must map trained sources"),
    ({"admission": "native", "source_weights": {"pm": 0.5}}, 422, "['pt'] missing (give 0 to leave a source out)"),
    ({"admission": "native", "steps": 0}, 422, "params.steps"),
    # a bad number is told before a boundary still to come (it was "no t_pm yet", then a 422 later)
    ({"admission": "e4p", "steps": -5}, 422, "params.steps must be an integer in [1, 10000000], got -5"),
    ({"admission": "e4p", "time_law": "gauss"}, 422, "params.time_law must be 'uniform' or 'beta'"),
])
def test_bad_train_requests_queue_nothing(api, project, params, status, message):
    r = api.post("/projects/p/jobs", json={"kind": "train", "params": params})
    assert r.status_code == status, r.text
    assert message in r.json()["detail"]
    assert _jobs(api) == []


def test_explicit_windows_for_some_sources_train_those(api, project):
    # windows for pt alone, in a project with pm data too, were a 422 unless params.sources said pt again
    r = api.post("/projects/p/jobs", json={"kind": "train", "params": {"admission": {"pt": [0, 1]}}})
    assert r.status_code == 202, r.text
    assert r.json()["params"]["datasets"] == {"pt": [project["pt"]]}
    r = api.post("/projects/p/jobs", json={"kind": "train", "params": {"admission": {"pm": [0.6, 1], "pt": [0, 1]}}})
    assert r.status_code == 202 and r.json()["params"]["datasets"] == {"pt": [project["pt"]], "pm": [project["pm"]]}


@pytest.mark.parametrize("sigma,status", [(0.5, 422), (0.0, 422), (0.49, 202)])
def test_a_diagnosis_sigma_is_taken_where_diagnose_pm_takes_it(api, project, sigma, status):
    """σ = 0.5 was queued and failed in the worker ("sigma must be in (0, 0.5)"): |AUC − 0.5| ≤ 0.5
    holds at every t. It is refused when asked, as a project's σ of 0.5 is."""
    r = api.post("/projects/p/jobs", json={"kind": "diagnose_pm", "params": {"sigma": sigma}})
    assert r.status_code == status, r.text
    if status == 422:
        assert r.json()["detail"] == f"params.sigma must be a number in (0, 0.5), got {sigma!r}"
        assert _jobs(api) == []
    assert api.patch("/projects/p", json={"sigma": 0.5}).status_code == 422


@pytest.mark.parametrize("name", ["folds", "repeats"])
@pytest.mark.parametrize("value,status", [(0, 422), (21, 422), (2.5, 422), (None, 202), (5, 202)])
def test_a_diagnosis_folds_and_repeats_are_taken_from_one_to_twenty(api, project, name, value, status):
    params = {} if value is None else {name: value}
    r = api.post("/projects/p/jobs", json={"kind": "diagnose_pm", "params": params})
    assert r.status_code == status, r.text
    if status == 422:
        assert r.json()["detail"] == f"params.{name} must be an integer in [1, 20], got {value!r}"
        assert _jobs(api) == []
    else:  # left out: the library's own default
        assert r.json()["params"][name] == (value or inspect.signature(diagnose_pm).parameters[name].default)


@pytest.mark.parametrize("field,value", [("episodes", 0), ("execute", "8"), ("seed", -1)])
def test_a_bad_simulator_field_is_named_where_it_is_given(api, project, field, value):
    # "params.episodes" sent a user to a param that evaluate with a simulator refuses
    r = api.post("/projects/p/jobs", json={"kind": "evaluate", "params": {
        "run_id": 1, "simulator": {"task": "insert", field: value}}})
    assert r.status_code == 422 and r.json()["detail"].startswith(f"params.simulator.{field} must be an integer"), r.text
    assert _jobs(api) == []


@pytest.mark.parametrize("kind,params,unknown", [
    ("train", {"admission": "native", "pi": {"pt": 0.5, "pm": 0.5}}, "['pi']"),  # source_weights, misspelt
    ("train", {"admission": "native", "windows": {"pt": [0, 1], "pm": [0.5, 1]}}, "['windows']"),  # admission's
    ("diagnose_pm", {"dataset_ids": [2]}, "['dataset_ids']"),  # pm_dataset_ids
    ("diagnose_tm", {"steps": 50}, "['steps']"),  # train_steps
    ("describe", {"dataset_id": 1, "force": True}, "['force']"),
    ("evaluate", {"run_id": 1, "simulator": "insertion", "episodes": 20}, "['episodes']"),  # simulator's
])
def test_a_param_the_kind_does_not_take_is_refused_not_ignored(api, project, kind, params, unknown):
    r = api.post("/projects/p/jobs", json={"kind": kind, "params": params})
    assert r.status_code == 422, r.text
    assert f"has no param(s) {unknown}" in r.json()["detail"]
    assert _jobs(api) == []


def _documented_params() -> dict[str, set[str]]:
    """The params docs/jobs.md lists for each job kind: the backticked names in the first
    column of the table under each "## `kind`" heading."""
    kinds, kind = {}, None
    for line in (ROOT / "docs" / "jobs.md").read_text().splitlines():
        if m := re.match(r"## `(\w+)`", line):
            kind = kinds.setdefault(m[1], set())
        elif kind is not None and line.startswith("| `"):
            kind.update(re.findall(r"`(\w+)`", line.split("|")[1]))
    return kinds


def test_docs_jobs_md_lists_exactly_the_params_each_kind_takes(api, project):
    documented = _documented_params()
    assert set(documented) == {"describe", "diagnose_pm", "diagnose_tm", "train", "evaluate"}
    for kind, names in documented.items():
        r = api.post("/projects/p/jobs", json={"kind": kind, "params": {"no_such_param": 1}})
        taken = set(ast.literal_eval(r.json()["detail"].split("it takes ", 1)[1]))
        assert names == taken - {"auto"}, kind  # `auto` marks the diagnoses an upload queued: not a user's


def test_a_projects_layout_changes_only_while_it_has_no_dataset(api, project):
    r = api.patch("/projects/p", json={"action_horizon": 10})
    assert r.status_code == 409 and "has 2 dataset(s), validated with its action_horizon" in r.json()["detail"]
    assert api.patch("/projects/p", json={"action_horizon": 2, "n_flow_times": 12}).json()["n_flow_times"] == 12
    r = api.patch("/projects/p", json={"context_keys": ["observation.state", "task_index"]})
    assert r.status_code == 409  # datasets first; on an empty project the keys themselves are checked
    assert api.post("/projects", json={"name": "empty"}).status_code == 201
    r = api.patch("/projects/empty", json={"context_keys": ["task_index"]})
    assert r.status_code == 422 and "cannot include ['task_index']" in r.json()["detail"]
    r = api.patch("/projects/empty", json={"action_horizon": 16, "context_keys": ["state"], "name": "other"})
    assert r.status_code == 422  # the name stays: keys and stations know the project by it
    out = api.patch("/projects/empty", json={"action_horizon": 16, "context_keys": ["state"]}).json()
    assert (out["action_horizon"], out["context_keys"]) == (16, ["state"])
    assert api.get("/projects/empty").json() == out
    assert api.patch("/projects/nope", json={"sigma": 0.1}).status_code == 404


def test_a_pm_dataset_given_as_pt_is_refused(api, project):
    r = api.post("/projects/p/jobs", json={"kind": "train", "params": {"admission": "native",
                                                                        "datasets": {"pt": [project["pm"]]}}})
    assert r.status_code == 422 and f"dataset {project['pm']}" in r.json()["detail"]
    assert "is a pm dataset, not pt" in r.json()["detail"]
    r = api.post("/projects/p/jobs", json={"kind": "diagnose_pm", "params": {"pm_dataset_ids": [project["pt"]]}})
    assert r.status_code == 422 and "is a pt dataset, not pm" in r.json()["detail"]
    assert _jobs(api) == []


def test_train_params_are_resolved_when_queued(api, project):
    r = api.post("/projects/p/jobs", json={"kind": "train", "params": {"admission": "native", "steps": 10}})
    assert r.status_code == 202
    p = r.json()["params"]
    assert p["datasets"] == {"pt": [project["pt"]], "pm": [project["pm"]]}
    assert p["windows"] == {"pt": [0, 1], "pm": [0, 1]} and p["boundary_ids"] == {}


def test_a_run_queued_on_a_stale_boundary_says_so_and_names_the_diagnosis_replacing_it(api, project, tmp_path):
    # a station uploads a day of pm data (auto_diagnose marks t_pm stale and queues diagnose_pm) and
    # queues an e4p run at once: the run's windows are fixed now, from the old t_pm, and nothing said so
    from app.db import get_database
    from app.models import Boundary

    with get_database(api.app_settings.db_url).write() as s:
        s.add(Boundary(project_id=1, kind="t_pm", value=0.7, ci_low=0.6, ci_high=0.8, settings={},
                       dataset_ids={"pt": [project["pt"]], "pm": [project["pm"]]}))
    fresh = api.post("/projects/p/jobs", json={"kind": "train", "params": {"admission": "e4p"}}).json()
    assert "stale" not in fresh["params"] and fresh["message"] == "queued"
    assert api.patch("/projects/p", json={"auto_diagnose": True}).status_code == 200
    body = write_parquet(gaussian_frames(6, 20, 2, 2.5, seed=9), tmp_path / "pm2.parquet").read_bytes()
    assert api.post("/projects/p/datasets", params={"source": "pm"}, content=body).status_code == 201
    [diag] = [j for j in api.get("/jobs", params={"kind": "diagnose_pm"}).json() if j["status"] == "queued"]
    job = api.post("/projects/p/jobs", json={"kind": "train", "params": {"admission": "e4p"}}).json()
    why = (f"t_pm = 0.7 (boundary 1) is stale, computed before pm dataset 3 was uploaded; diagnose_pm job "
           f"{diag['id']}, queued, reads it again: queue the run once that has run to train with the new one")
    assert job["params"]["windows"]["pm"] == [0.7, 1.0] and job["params"]["stale"] == {"t_pm": why}
    assert job["message"] == f"queued ({why})"
    # a native run reads no boundary: nothing to say
    native = api.post("/projects/p/jobs", json={"kind": "train", "params": {"admission": "native"}}).json()
    assert "stale" not in native["params"]
    # nor did a snippet pasted into a training config: it carries where each window came from
    code = api.get("/projects/p/admission", params={"format": "lerobot"}).text
    assert "# pm on [0.7, 1]: t_pm = 0.7 [0.6, 0.8], boundary 1\n" in code
    assert ("# t_pm = 0.7 (boundary 1) is stale, computed before pm dataset 3 was uploaded; diagnose_pm "
            f"job {diag['id']}, queued, reads it again: fetch this snippet again once that has run\n") in code


def test_admission_snippets_carry_a_boundarys_warnings_and_the_diagnosis_on_its_way(api, project):
    """Curves that never cross read t_tm = 1, tm admitted everywhere (native co-training), with a
    warning on the boundary that the snippet left out; a source without its boundary was told to
    queue the diagnosis that auto_diagnose had queued already."""
    body = {"t": [0.0, 0.5, 1.0], "d_act": [1.0, 0.9, 0.8], "d_ctx": [0.0, 0.1, 0.2]}
    b = api.post("/projects/p/curves", json=body).json()["t_tm"]
    assert b["value"] == 1.0 and b["warnings"]
    diag = api.post("/projects/p/jobs", json={"kind": "diagnose_pm"}).json()
    for fmt in ("openpi", "lerobot", "openpi-jax"):
        code = api.get("/projects/p/admission", params={"format": fmt}).text
        assert f"# tm on [0, 1]: t_tm = 1, boundary {b['id']}\n" in code  # external curves: no job, no interval
        assert f"# warning (t_tm): {b['warnings'][0]}\n" in code and "the curves never cross" in code
        assert (f"# pm left out: the project has no t_pm yet (diagnose_pm job {diag['id']} is queued: fetch "
                "this snippet again once it has run)") in code
        assert "stale" not in code
        drawn = _run_snippet(code, source_index=[0, 1, 1])
        assert drawn and all(len(t) == 3 for t in drawn)


def test_external_reliance_curves_give_t_tm_and_windows(api, project):
    assert api.get("/projects/p/boundaries").json() == {"t_pm": None, "t_tm": None}
    body = {"t": [0.0, 0.25, 0.5, 0.75, 1.0], "d_act": [1.0, 0.8, 0.5, 0.2, 0.1],
            "d_ctx": [0.0, 0.2, 0.6, 0.8, 0.9], "source": "pi05 probe on the lab's GPUs"}
    r = api.post("/projects/p/curves", json=body)
    assert r.status_code == 201, r.text
    t_tm = r.json()["t_tm"]["value"]
    # d_act − d_ctx goes 0.6 → −0.1 between t = 0.25 and 0.5: crossing at 0.25 + 0.6/0.7·0.25
    assert t_tm == pytest.approx(0.25 + 0.6 / 0.7 * 0.25)
    b = api.get("/projects/p/boundaries").json()
    assert b["t_pm"] is None and b["t_tm"]["value"] == t_tm
    assert b["t_tm"]["settings"]["source"] == "pi05 probe on the lab's GPUs"
    assert api.get("/projects/p/curves", params={"kind": "reliance"}).json()["d_act"] == body["d_act"]
    w = api.get("/projects/p/admission").json()
    assert w == {"pt": [0.0, 1.0], "pm": None, "tm": [0.0, t_tm]}
    snippet = api.get("/projects/p/admission", params={"format": "openpi"}).text
    assert "TimeSampler" in snippet and f"{t_tm}" in snippet and "'pm'" not in snippet
    lerobot = api.get("/projects/p/admission", params={"format": "lerobot"}).text
    assert "sampler.sample_time(batch" in lerobot and "time=sampler.sample(batch" in lerobot
    # both snippets run as pasted, against trainers that take (or draw) t as LeRobot's and openpi's do
    drawn = _run_snippet(lerobot, source_index=[0, 1, 1, 0, 1])
    assert len(drawn) == 2 and all(len(t) == 5 for t in drawn)  # SmolVLA's time=, then pi0's sample_time
    assert all(0 < t[i] <= 1 for t in drawn for i in (0, 3)) and all(t[i] <= t_tm for t in drawn for i in (1, 2, 4))
    [t] = _run_snippet(snippet, source_index=[1, 1, 0])
    assert t[0] <= t_tm and t[1] <= t_tm and 0 < t[2] <= 1
    bad = {**body, "t": [0.0, 0.5, 0.25, 0.75, 1.0]}
    assert api.post("/projects/p/curves", json=bad).status_code == 422
    assert len(api.get("/projects/p/boundaries/history").json()) == 1


def test_the_openpi_jax_snippet_draws_openpis_time_law_truncated_to_each_window(api, project):
    """openpi's JAX Pi0 draws t in compute_loss, under jit, where TimeSampler (torch) cannot run.
    The snippet's draw, run as pasted with real jax, follows Beta(1.5, 1)·0.999 + 0.001 truncated
    to each source's window: its empirical CDF against the exact one, source by source."""
    jax = pytest.importorskip("jax")
    import numpy as np

    from app.db import get_database
    from app.models import Boundary, Project

    body = {"t": [0.0, 0.25, 0.5, 0.75, 1.0], "d_act": [1.0, 0.8, 0.5, 0.2, 0.1], "d_ctx": [0.0, 0.2, 0.6, 0.8, 0.9]}
    assert api.post("/projects/p/curves", json=body).status_code == 201
    with get_database(api.app_settings.db_url).write() as s:
        pid = s.query(Project).filter_by(name="p").one().id
        s.add(Boundary(project_id=pid, kind="t_pm", value=0.62, ci_low=0.5, ci_high=0.7, settings={},
                       dataset_ids={"pt": [project["pt"]], "pm": [project["pm"]]}))
    windows = api.get("/projects/p/admission").json()
    r = api.get("/projects/p/admission", params={"format": "openpi-jax"})
    assert r.status_code == 200 and "time = jax.random.beta(time_rng, 1.5, 1, batch_shape)" in r.text
    n = 20_000
    index = np.repeat(np.arange(3), n)
    ns = {"time_rng": jax.random.PRNGKey(0), "source_index": jax.numpy.asarray(index)}
    exec(r.text, ns)
    t = np.asarray(ns["time"], np.float64)
    assert ns["SOURCES"] == ["pt", "pm", "tm"] and t.shape == (3 * n,)

    def cdf(v):  # openpi's law: 0.999·X + 0.001, X ~ Beta(1.5, 1), whose CDF is x^1.5
        return np.clip((v - 0.001) / 0.999, 0, 1) ** 1.5

    for i, source in enumerate(ns["SOURCES"]):
        lo, hi = windows[source]
        x = np.sort(t[index == i])
        assert lo <= x[0] and x[-1] <= hi, (source, x[0], x[-1])
        truncated = (cdf(x) - cdf(lo)) / (cdf(hi) - cdf(lo))
        ks = np.abs(truncated - np.arange(1, n + 1) / n).max()
        assert ks < 0.015, (source, ks)  # 1.95/√n: the 0.1 % critical value
    # and under jit, where compute_loss runs
    jitted = jax.jit(ns["admitted_time"])(jax.random.PRNGKey(0), ns["source_index"])
    np.testing.assert_allclose(np.asarray(jitted), t, atol=1e-6)


def test_one_idempotency_key_sent_with_different_requests_is_refused_not_replayed(api, project):
    """A station that sent one fixed Idempotency-Key with every POST got its first job back for
    each later one, and nothing else was queued: another body under a used key is now a 422 (the
    IETF draft's answer); a retry of the same body still gets the first answer."""
    same = {"Idempotency-Key": "station-3"}
    first = api.post("/projects/p/jobs", json={"kind": "describe", "params": {"dataset_id": project["pt"]}},
                     headers=same)
    assert first.status_code == 202
    retry = api.post("/projects/p/jobs", json={"kind": "describe", "params": {"dataset_id": project["pt"]}},
                     headers=same)
    assert retry.json() == first.json() and retry.headers["idempotent-replayed"] == "true"
    other = api.post("/projects/p/jobs", json={"kind": "describe", "params": {"dataset_id": project["pm"]}},
                     headers=same)
    assert other.status_code == 422 and "already used for another POST /projects/p/jobs (a different body)" in \
        other.json()["detail"]
    assert [j["id"] for j in _jobs(api)] == [first.json()["id"]]
    # the key's first route still says so; a project under another body too
    assert "already used for POST /projects/p/jobs" in api.post("/projects", json={"name": "q"}, headers=same).text
    assert api.post("/projects", json={"name": "q"}, headers={"Idempotency-Key": "k2"}).status_code == 201
    r = api.post("/projects", json={"name": "r"}, headers={"Idempotency-Key": "k2"})
    assert r.status_code == 422 and "a different body" in r.json()["detail"]
    assert sorted(p["name"] for p in api.get("/projects").json()) == ["p", "q"]


@pytest.mark.parametrize("path,body,message", [
    # what Python's json writes for float("nan") and float("inf"), echoed in FastAPI's 422 (a 500 before)
    ("/projects", '{"name": "q", "action_horizon": Infinity}', "Input should be a finite number"),
    ("/projects", '{"name": "q", "sigma": NaN}', "sigma"),
    ("/projects/p/jobs", '{"kind": "train", "params": {"admission": "native", "loss_weights": {"pt": 1, "pm": Infinity}}}',
     "params.loss_weights.pm is inf: every number in a job's params must be finite"),
    ("/projects/p/jobs", '{"kind": "diagnose_pm", "params": {"sigma": [0.1, NaN]}}', "params.sigma[1] is nan"),
])
def test_non_finite_numbers_in_a_body_are_a_422_and_queue_nothing(api, project, path, body, message):
    r = api.post(path, content=body, headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and message in json.dumps(r.json()["detail"]), r.text
    assert _jobs(api) == [] and [p["name"] for p in api.get("/projects").json()] == ["p"]


@pytest.mark.parametrize("body,message", [
    # Python's json, httpx's included, writes NaN and Infinity unless told not to
    ('{"t": [0, 0.5, 1], "d_act": [1, 0.5, 0.1], "d_ctx": [0, 0.5, 1], "d_act_low": [NaN, 0.4, 0]}',
     "d_act_low must hold one finite number per t (3)"),
    ('{"t": [0, 0.5, 1], "d_act": [1, 0.5, 0.1], "d_ctx": [0, 0.5, 1], "d_ctx_high": [1, Infinity, 1]}',
     "d_ctx_high must hold one finite number per t (3)"),
    ('{"t": [0, 0.5, 1], "d_act": [1, 0.5, 0.1], "d_ctx": [0, 0.5, 1], "d_ctx_low": [0, 0.4]}',
     "d_ctx_low must hold one finite number per t (3)"),
    ('{"t": [0, 0.5, 1], "d_act": [1, -0.5, 0.1], "d_ctx": [0, 0.5, 1]}', "none is negative"),
])
def test_bad_external_curves_are_refused_and_store_nothing(api, project, body, message):
    """A NaN band was stored (with a t_tm beside it) and its answer a 500; the curve then
    could not be served to anyone, the dashboard included."""
    r = api.post("/projects/p/curves", content=body, headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and message in str(r.json()["detail"]), r.text
    assert api.get("/projects/p/boundaries/history").json() == []
    assert api.get("/projects/p/curves", params={"kind": "reliance"}).status_code == 404


def test_admission_snippets_leave_out_a_source_admitted_nowhere_and_still_run(api, project):
    """t_tm = 0 (context reliance dominates everywhere) gives tm the empty window [0, 0], which
    AdmissionWindows refuses: the snippet leaves tm out and says why, as training does, and pm
    without a t_pm yet is named too, where both went unsaid."""
    body = {"t": [0.0, 0.5, 1.0], "d_act": [0.1, 0.1, 0.1], "d_ctx": [1.0, 1.0, 1.0]}
    b = api.post("/projects/p/curves", json=body).json()["t_tm"]
    assert b["value"] == 0.0
    assert api.get("/projects/p/admission").json() == {"pt": [0.0, 1.0], "pm": None, "tm": [0.0, 0.0]}
    for fmt in ("openpi", "lerobot", "openpi-jax"):
        code = api.get("/projects/p/admission", params={"format": fmt}).text
        assert f"# tm left out: t_tm = 0 (boundary {b['id']}) admits it nowhere" in code
        assert "# pm left out: the project has no t_pm yet (queue diagnose_pm)" in code
        assert "['pt'], law=" in code or "SOURCES = ['pt']\n" in code
        drawn = _run_snippet(code, source_index=[0, 0, 0])
        assert drawn and all(len(t) == 3 and all(0 < x <= 1 for x in t) for t in drawn)


def test_curves_and_runs_404_with_a_reason(api, project):
    r = api.get("/projects/p/curves", params={"kind": "auc"})
    assert r.status_code == 404 and "queue a diagnosis job first" in r.json()["detail"]
    assert api.get("/runs/12345").status_code == 404
    r = api.get("/projects/p/runs/compare", params={"ids": "a,b"})
    assert r.status_code == 422
    r = api.post("/projects/p/jobs", json={"kind": "evaluate", "params": {"run_id": 5}})
    assert r.status_code == 422 and "run 5 does not exist" in r.json()["detail"]


def test_compare_says_when_the_success_rates_come_from_different_simulator_tasks(api, project):
    """One run scored on the precise insert, one on the coarse slot: their success rates stood side
    by side as if the second had done better. The comparison says they do not compare."""
    from app.db import get_database
    from app.models import Project, Run

    def sim(task, rate, conditions="full"):
        return {"kind": "simulator", "task": task, "conditions": conditions, "success_rate": rate, "ci_low": 0.0,
                "ci_high": 1.0}

    ids = []
    with get_database(api.app_settings.db_url).write() as s:
        pid = s.query(Project).filter_by(name="p").one().id
        for evaluation in ({"3": sim("coarse", 0.9), "5": sim("insert", 0.2)}, {"4": sim("insert", 0.3)},
                           {"6": sim("coarse", 0.95)}, {"8": sim("insert", 0.25, "narrow")}):
            run = Run(project_id=pid, admission="native", windows={"pt": [0, 1]}, dataset_ids={"pt": [project["pt"]]},
                      config={}, evaluation=evaluation)
            s.add(run)
            s.flush()
            ids.append(run.id)
    compare = lambda *runs: api.get("/projects/p/runs/compare", params={"ids": ",".join(map(str, runs))}).json()  # noqa: E731
    assert compare(ids[0], ids[1])["warnings"] == []  # each run's newest: both on 'insert'
    (said,) = compare(ids[1], ids[2])["warnings"]
    assert f"run {ids[1]} on 'insert' (full conditions), run {ids[2]} on 'coarse' (full conditions)" in said
    assert "they do not compare" in said
    assert compare(ids[1], ids[3])["warnings"] != []  # the same task where a teleop station collects: narrow
    assert compare(ids[2])["warnings"] == []


def test_compare_says_when_the_action_errors_were_scored_on_different_episodes_or_the_training_ones(api, project):
    """One run's action error on its held-out pt episodes, another's on a pt dataset it never saw, a
    third's on the dataset it trained on: side by side in `runs compare` and the dashboard, the third
    read as the most precise. The comparison says which do not compare, and why."""
    from app.db import get_database
    from app.models import Project, Run

    pt = project["pt"]

    def offline(ids, held_out=False, steps=10):
        return {"kind": "offline", "action_mse": 0.01, "dataset_ids": ids, "held_out": held_out, "steps": steps}

    ids = []
    with get_database(api.app_settings.db_url).write() as s:
        pid = s.query(Project).filter_by(name="p").one().id
        for evaluation, seed in (({"3": offline([pt], held_out=True)}, 0), ({"4": offline([pt], held_out=True)}, 0),
                                 ({"5": offline([pt], held_out=True)}, 1), ({"6": offline([77])}, 0),
                                 ({"7": offline([pt])}, 0), ({"8": offline([77], steps=20)}, 0),
                                 ({"9": {k: v for k, v in offline([pt]).items() if k != "steps"}}, 0)):
            run = Run(project_id=pid, admission="native", windows={"pt": [0, 1]}, dataset_ids={"pt": [pt]},
                      config={"val_fraction": 0.1, "seed": seed}, evaluation=evaluation)
            s.add(run)
            s.flush()
            ids.append(run.id)
    compare = lambda *runs: api.get("/projects/p/runs/compare", params={"ids": ",".join(map(str, runs))}).json()  # noqa: E731
    # the same split (datasets, val_fraction, seed): the same held-out episodes
    assert compare(ids[0], ids[1])["warnings"] == []
    (said,) = compare(ids[0], ids[2])["warnings"]  # another seed drew other episodes
    assert said.startswith("the action errors were scored on different pt episodes (run "
                           f"{ids[0]} on the episodes it held out of pt datasets [{pt}] (val_fraction 0.1, seed 0), "
                           f"run {ids[2]} on the episodes it held out of pt datasets [{pt}] (val_fraction 0.1, "
                           "seed 1)): they do not compare"), said
    (said,) = compare(ids[0], ids[3])["warnings"]
    assert f"run {ids[3]} on pt datasets [77]" in said
    apart, fit = compare(ids[0], ids[4])["warnings"]
    assert fit == (f"run {ids[4]}'s action error was scored on pt datasets it trained on ([{pt}]): it measures "
                   "the fit to its own episodes, not the precision on new ones")
    (said,) = compare(ids[3], ids[5])["warnings"]  # the same episodes, sampled with 10 and 20 Euler steps
    assert said.startswith(f"the action errors were sampled with different Euler steps (run {ids[3]} with 10, "
                           f"run {ids[5]} with 20)"), said
    # an evaluation from before its result named its Euler steps or what the run trained on: read off the run
    (fit,) = compare(ids[6])["warnings"]
    assert fit.startswith(f"run {ids[6]}'s action error was scored on pt datasets it trained on"), fit


def test_compare_keeps_each_kind_of_evaluation(api, project):
    """A run scored offline and in the simulator shows both figures, each its newest (by job id)."""
    from app.db import get_database
    from app.models import Project, Run

    sim = {"kind": "simulator", "success_rate": 0.5, "ci_low": 0.3, "ci_high": 0.7}
    with get_database(api.app_settings.db_url).write() as s:
        pid = s.query(Project).filter_by(name="p").one().id
        run = Run(project_id=pid, admission="native", windows={"pt": [0, 1]}, dataset_ids={"pt": [project["pt"]]},
                  config={}, evaluation={"7": {"kind": "offline", "action_mse": 3.0}, "10": sim,
                                         "9": {"kind": "offline", "action_mse": 2.0}})
        s.add(run)
        s.flush()
        run_id = run.id
    (row,) = api.get("/projects/p/runs/compare", params={"ids": str(run_id)}).json()["runs"]
    assert row["action_mse"] == 2.0 and row["success_rate"] == 0.5  # before: only the last one stored, job 9's
    assert row["evaluation"] == sim and row["evaluations"]["offline"]["action_mse"] == 2.0
    # a run named twice (the dashboard lists every run of the project) is one column of the comparison
    rows = api.get("/projects/p/runs/compare", params={"ids": f"{run_id},{run_id}"}).json()["runs"]
    assert [r["run_id"] for r in rows] == [run_id]


def _run_snippet(code: str, source_index: list[int]) -> list[list[float]]:
    """Run an admission snippet as a training step would, with a policy that does what LeRobot's
    and openpi's do with t: take it as `time=`, or draw it from `self.model.sample_time` (or, for
    openpi's JAX models, with the names compute_loss has where it draws t)."""
    if "import jax" in code:  # openpi's JAX compute_loss: its time_rng, and the batch's source_index
        jax = pytest.importorskip("jax")
        ns = {"time_rng": jax.random.PRNGKey(0), "source_index": jax.numpy.asarray(source_index)}
        exec(code, ns)
        return [[float(x) for x in ns["time"]]]
    import torch

    drawn = []

    class Model(torch.nn.Module):
        def sample_time(self, bsize, device):
            return torch.full((bsize,), 0.5, device=device)

        def forward(self, observation, actions, noise=None, time=None):  # openpi's PI0Pytorch
            time = self.sample_time(actions.shape[0], actions.device) if time is None else time
            drawn.append(time.tolist())
            return torch.zeros_like(actions)

    class Policy(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.model = Model()

        def forward(self, batch, noise=None, time=None):  # SmolVLA's; pi0's takes no time
            actions = batch["action"]
            return self.model(None, actions, time=time).mean(), {}

    index = torch.tensor(source_index)
    actions = torch.zeros(len(source_index), 4, 2)
    exec(code, {"policy": Policy(), "model": Model(), "batch": {"source_index": index, "action": actions},
                "device": "cpu", "source_index": index, "observation": None, "actions": actions})
    return drawn


def test_a_boundary_at_the_end_of_the_axis_leaves_its_source_out_of_an_e4p_run(api, project, tmp_path):
    """t_pm = 1 (pm told from pt at every flow time, as a small or very different pm gives) admits pm
    nowhere: an ε4P run of the project's data trains without it and says so, where it was a 422
    about an empty window; a run that names pm is refused with what to do."""
    from app.db import get_database
    from app.models import Boundary

    body = write_parquet(gaussian_frames(6, 20, 2, 1.0, seed=7), tmp_path / "tm.parquet").read_bytes()
    assert api.post("/projects/p/datasets", params={"source": "tm"}, content=body).status_code == 201
    with get_database(api.app_settings.db_url).write() as s:
        s.add_all([Boundary(project_id=1, kind="t_pm", value=1.0, ci_low=1.0, ci_high=1.0, settings={},
                            dataset_ids={"pt": [project["pt"]], "pm": [project["pm"]]}),
                   Boundary(project_id=1, kind="t_tm", value=0.4, settings={}, dataset_ids={"pt": [project["pt"]]})])
    r = api.post("/projects/p/jobs", json={"kind": "train", "params": {"admission": "e4p"}})
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["params"]["windows"] == {"pt": [0.0, 1.0], "tm": [0.0, 0.4]} and "pm" not in job["params"]["datasets"]
    assert job["params"]["left_out"] == {"pm": "t_pm = 1 (boundary 1) admits pm nowhere under e4p admission"}
    assert job["message"] == "queued (t_pm = 1 (boundary 1) admits pm nowhere under e4p admission: left out)"
    assert job["params"]["boundary_ids"] == {"t_pm": 1, "t_tm": 2}  # t_pm decided it
    # the opposite windows put pm at [0, t_pm]: all of it
    r = api.post("/projects/p/jobs", json={"kind": "train", "params": {"admission": "opposite"}})
    assert r.json()["params"]["windows"] == {"pt": [0.0, 1.0], "pm": [0.0, 1.0], "tm": [0.4, 1.0]}
    for named in ({"sources": ["pt", "pm"]}, {"datasets": {"pt": [project["pt"]], "pm": [project["pm"]]}},
                  {"loss_weights": {"pm": 0.5}}):
        r = api.post("/projects/p/jobs", json={"kind": "train", "params": {"admission": "e4p", **named}})
        assert r.status_code == 422 and "admits pm nowhere under e4p admission: train without it" in r.text, r.text
    r = api.post("/projects/p/jobs", json={"kind": "train", "params": {"admission": "e4p", "loss_weights": 5}})
    assert r.status_code == 422 and "loss_weights" in r.text  # not a mapping: said as before, not a 500


def test_diagnose_tm_probes_only_a_run_trained_on_pt_alone_over_all_of_the_axis(api, project):
    """t_tm is read from a pt-only policy. Probing an ε4P run (pt, pm and tm) was queued, and its
    t_tm (0.230 where the probe read 0.128) became the boundary the next ε4P run trained with."""
    from app.db import get_database
    from app.models import Project, Run

    runs = {}
    with get_database(api.app_settings.db_url).write() as s:
        pid = s.query(Project).filter_by(name="p").one().id
        for name, windows, pi in (("e4p", {"pt": [0, 1], "pm": [0.7, 1]}, {"pt": 0.5, "pm": 0.5}),
                                  ("pm weighed 0", {"pt": [0, 1], "pm": [0, 1]}, {"pt": 1.0, "pm": 0.0}),
                                  ("pt on half", {"pt": [0, 0.5]}, {"pt": 1.0}),
                                  ("pt only", {"pt": [0.0, 1.0]}, {"pt": 1.0})):
            run = Run(project_id=pid, admission="native", windows=windows, pi=pi, dataset_ids={"pt": [project["pt"]]},
                      config={}, status="succeeded", checkpoint_sha256="0" * 64)
            s.add(run)
            s.flush()
            runs[name] = run.id
    probe = lambda name: api.post("/projects/p/jobs", json={"kind": "diagnose_tm",  # noqa: E731
                                                            "params": {"run_id": runs[name]}})
    r = probe("e4p")
    assert r.status_code == 422 and r.json()["detail"].startswith(
        f'run {runs["e4p"]} trained on pt, pm (π {{"pt": 0.5, "pm": 0.5}}): t_tm is read from a policy trained on '
        "pt alone over all of [0, 1]"), r.text
    r = probe("pt on half")
    assert r.status_code == 422 and "trained pt on the window [0.0, 0.5] only" in r.json()["detail"], r.text
    assert _jobs(api) == []
    assert probe("pm weighed 0").status_code == probe("pt only").status_code == 202


@pytest.mark.parametrize("context", ["none", "constant"])
def test_diagnose_tm_of_pt_whose_context_never_changes_is_refused_and_not_auto_queued(api, tmp_path, context):
    """With nothing to swap, d_ctx is 0 at every t: the job trained a probe for minutes and read
    t_tm = 1, with advice to train it longer that could not help."""
    frames = gaussian_frames(6, 20, 2, 1.0, seed=0)
    if context == "constant":
        frames.context[:] = [0.5, -2.0]
    assert api.post("/projects", json={"name": "p", "action_horizon": 2,
                                       "context_keys": [] if context == "none" else ["observation.state"]}
                    ).status_code == 201
    body = write_parquet(frames, tmp_path / "pt.parquet").read_bytes()
    up = api.post("/projects/p/datasets", params={"source": "pt"}, content=body)
    assert up.status_code == 201
    assert [j["kind"] for j in _jobs(api)] == []  # auto_diagnose: nothing t_tm could be read from
    # and the upload says so, where a station learnt it only by asking for diagnose_tm by name
    (note,) = up.json()["stats"]["notes"]
    assert note.startswith("it has no context" if context == "none" else "its context (observation.state) is the "
                           "same in every frame") and "t_tm cannot be read from pt data like it" in note, note
    r = api.post("/projects/p/jobs", json={"kind": "diagnose_tm", "params": {}})
    said = "is empty: the project reads no context columns" if context == "none" else \
        "is the same in every frame (0.5, -2)"
    assert r.status_code == 422 and r.json()["detail"].startswith(
        f"t_tm cannot be read from the pt data of project 'p': its context {said}, so no policy can rely on it"), r.text
    assert _jobs(api) == []
