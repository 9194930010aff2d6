"""The reproduction script end to end, in its smallest mode, against a real server
and worker: simulated uploads → diagnose_pm → diagnose_tm → train → simulator evaluate."""

import json
import sys

from ..helpers import ADMIN, ROOT, wait_job

sys.path.insert(0, str(ROOT / "bench"))


def test_tiny_paper_tables_through_the_service(service, tmp_path):
    import paper_tables

    service.start_server(workers=2)
    out = tmp_path / "results"
    res = paper_tables.main(["--tiny", "--url", service.url, "--key", ADMIN, "--out", str(out)])
    cells, skipped = res["cells"], res["skipped"]
    for p in ("insert", "coarse"):
        for cell in ("native / pt", "native / pt+pm", "native / pt+tm", "native / pt+pt+", "e4p / pt+pm",
                     "e4p / pt+tm", "e4p / pt+pm+tm"):
            name = f"{p} / {cell}"
            if cell.startswith("e4p") and name in skipped:
                # tiny data can put a boundary at 0 or 1, which admits its source nowhere: a run that
                # names that source's datasets is refused, and the table reports the refusal with its
                # reason instead of dropping the cell
                assert "admits" in skipped[name] and "nowhere" in skipped[name] and name not in cells
                continue
            c = cells[name]
            assert c["seeds"] == 1 and 0.0 <= c["mean"] <= 1.0 and c["episodes"] == 20
            assert c["pooled_ci"][0] <= c["mean"] <= c["pooled_ci"][1]
    for p in ("insert", "coarse"):
        b = res["boundaries"][p]
        assert 0.0 <= b["t_pm"]["value"] <= 1.0 and 0.0 <= b["t_tm"]["value"] <= 1.0
    text = (out / "paper_tables_tiny.md").read_text()
    assert "Table 3" in text and "Figure 5b" in text and "What the numbers say" in text
    assert json.loads((out / "paper_tables_tiny.json").read_text())["cells"] == json.loads(json.dumps(cells))
    for png in ("auc_curve", "reliance_curves", "sweep_boundaries"):
        assert (out / "plots_tiny" / f"{png}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    with service.client() as c:
        # every evaluation is stored on its run, closed-loop, with its interval
        raw = res["raw"]["insert / e4p / pt+pm"][0]
        run = c.get(f"/runs/{raw['run_id']}").json()
        (ev,) = run["evaluation"].values()
        assert ev["kind"] == "simulator" and ev["episodes"] == 20 and ev["successes"] == raw["successes"]
        cmp = c.get("/projects/insert/runs/compare", params={"ids": str(raw["run_id"])}).json()
        assert cmp["runs"][0]["success_rate"] == raw["success_rate"]
        # bad simulator requests are refused before anything is queued
        for sim, msg in (({"task": "peg"}, "task one of"), ({"task": "insert", "episodes": 0}, "episodes"),
                         ({"task": "insert", "conditions": "wide"}, "conditions"), ({"task": "insert", "x": 1},
                                                                                     "unknown field")):
            r = c.post("/projects/insert/jobs", json={"kind": "evaluate",
                                                      "params": {"run_id": raw["run_id"], "simulator": sim}})
            assert r.status_code == 422 and msg in r.json()["detail"], r.text
        # a policy that was not trained on simulator data is refused with the reason, nothing queued
        assert c.post("/projects", json={"name": "other", "action_horizon": 2}).status_code == 201
        from e4p.data import write_parquet
        from e4p.sim import CONTEXT_NAMES

        from ..helpers import gaussian_frames

        body = write_parquet(gaussian_frames(4, 10, 2, 1.0, 0), tmp_path / "g.parquet").read_bytes()
        assert c.post("/projects/other/datasets", params={"source": "pt"}, content=body).status_code == 201
        tr = c.post("/projects/other/jobs", json={"kind": "train", "params": {"admission": "native", "steps": 5}})
        run_id = wait_job(c, tr.json()["id"], timeout=120)["result"]["run_id"]
        before = c.get("/jobs", params={"project": "other"}).json()
        sim = {"kind": "evaluate", "params": {"run_id": run_id, "simulator": "insert"}}
        e = c.post("/projects/other/jobs", json=sim)
        # read off the layout of the run's datasets: such a job was queued and failed once a worker loaded the policy
        assert e.status_code == 422, e.text
        k = len(CONTEXT_NAMES)
        assert e.json()["detail"] == (f"run {run_id}'s policy maps 2 context values to 2-D actions; the simulator "
                                      f"needs a policy trained on simulator data ({k} context values, or {k + 1} with "
                                      "the task index, and 2-D actions)")
        assert c.get("/jobs", params={"project": "other"}).json() == before
        # its datasets deleted, the job finds it out from the policy itself, and says it as the 422 did
        for ds in c.get("/projects/other/datasets").json():
            assert c.delete(f"/datasets/{ds['id']}").status_code == 204
        e = c.post("/projects/other/jobs", json=sim)
        job = wait_job(c, e.json()["id"], timeout=120)
        assert job["status"] == "failed" and job["error"].startswith("this run's policy maps 2 context values to 2-D")
        assert job["message"].startswith("this run's policy maps")  # the reason in the message every list shows
