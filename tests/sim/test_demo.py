"""`e4p demo` in a terminal against a real server and worker, as the README's tour runs it."""

import json
import os
import re
import signal
import subprocess
import sys

from ..helpers import ADMIN, ROOT


def test_demo_reaches_both_boundaries_and_compares_native_with_e4p(service):
    service.start_server(workers=2)
    env = {**service.env, "E4P_URL": service.url, "E4P_API_KEY": ADMIN}
    r = subprocess.run([sys.executable, "-m", "app.cli", "demo", "--steps", "60", "--eval-episodes", "20",
                        "--episodes", "20,12,6", "--json"], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout)
    b = out["boundaries"]
    assert 0 <= b["t_pm"]["value"] <= 1 and 0 <= b["t_tm"]["value"] <= 1 and not b["t_tm"]["stale"]
    runs = {row["admission"]: row for row in out["compare"]["runs"]}
    assert set(runs) == {"native", "e4p"}
    assert runs["native"]["windows"] == {"pt": [0.0, 1.0], "pm": [0.0, 1.0], "tm": [0.0, 1.0]}
    assert runs["e4p"]["windows"] == {"pt": [0.0, 1.0], "pm": [b["t_pm"]["value"], 1.0], "tm": [0.0, b["t_tm"]["value"]]}
    for row in runs.values():
        ev = row["evaluation"]
        assert ev["kind"] == "simulator" and ev["episodes"] == 20 and row["success_rate"] == ev["successes"] / 20
    assert out["dashboard"] == f"{service.url}/#project=demo"
    # the verdict claims a difference only where the two success intervals are apart
    (e, n) = (runs[a]["evaluations"]["simulator"] for a in ("e4p", "native"))
    apart = e["ci_low"] > n["ci_high"] or e["ci_high"] < n["ci_low"]
    assert out["verdict"].startswith("no difference") != apart, out["verdict"]
    assert f"ε4P {runs['e4p']['success_rate']:.3f}" in out["verdict"]
    assert "uploaded pm: 12 episodes" in r.stderr and "uploaded tm: 6 episodes" in r.stderr and "t_pm =" in r.stderr
    # the windows as the table gives them, to 4 digits (they were JSON, with Python's 17)
    windows = f"pt=[0,1] pm=[{b['t_pm']['value']:.4g},1] tm=[0,{b['t_tm']['value']:.4g}]"
    assert re.search(rf"training e4p on pt\+pm\+tm \(60 steps, job \d+, windows {re.escape(windows)}\)", r.stderr), \
        r.stderr
    # run again: the same data deduplicates, the boundaries stand, two more runs are trained
    again = subprocess.run([sys.executable, "-m", "app.cli", "demo", "--steps", "60", "--eval-episodes", "20",
                            "--episodes", "20,12,6"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "dashboard:" in again.stdout and "#project=demo" in again.stdout
    assert "native" in again.stdout.splitlines()[-2]  # the verdict, above the dashboard's address
    # each run's success as `runs compare` gives it: successes of episodes, the interval to 3 digits
    assert len(re.findall(r" \d+/20 \[\d\.\d{3}, \d\.\d{3}\]", again.stdout)) == 2, again.stdout
    with service.client() as c:
        assert len(c.get("/projects/demo/datasets").json()) == 3
        probes = [j["params"]["train_steps"] for j in c.get("/jobs", params={"kind": "diagnose_tm"}).json()]
        assert probes == [60]  # the boundary stood
        # each evaluate job's message names its run and gives the figure as runs compare does
        said = [j["message"] for j in c.get("/jobs", params={"kind": "evaluate"}).json()]
        assert len(said) == 4 and all(re.fullmatch(r"run \d+: success \d+/20 \[\d\.\d{3}, \d\.\d{3}\] on 'insert'", m)
                                      for m in said), said
    # another budget: t_tm is read again off a probe trained as long as the runs it is compared with
    other = subprocess.run([sys.executable, "-m", "app.cli", "demo", "--steps", "40", "--eval-episodes", "5",
                            "--episodes", "20,12,6", "--json"], cwd=ROOT, env=env, capture_output=True, text=True,
                           timeout=600)
    assert other.returncode == 0, other.stderr[-3000:]
    with service.client() as c:
        probes = [j["params"]["train_steps"] for j in c.get("/jobs", params={"kind": "diagnose_tm"}).json()]
        assert probes == [40, 60]  # newest first
        assert json.loads(other.stdout)["boundaries"]["t_tm"]["job_id"] == c.get(
            "/jobs", params={"kind": "diagnose_tm"}).json()[0]["id"]
        assert len(c.get("/jobs", params={"kind": "diagnose_pm"}).json()) == 1


def test_demo_refuses_a_project_holding_a_labs_own_data_and_a_key_that_cannot_queue_jobs(service, tmp_path):
    # `e4p demo --project atx` typed for the lab's project uploaded simulated demos into it and trained
    # on them with the lab's; a station's key uploaded all three before its first job was refused
    from e4p.data import write_parquet

    from ..helpers import gaussian_frames

    service.start_server(workers=0)
    write_parquet(gaussian_frames(4, 30, 2, 1.0, seed=1), tmp_path / "teleop.parquet")
    with service.client() as c:
        assert c.post("/projects", json={"name": "atx", "action_horizon": 16, "auto_diagnose": False}).status_code == 201
        r = c.post("/projects/atx/datasets", params={"source": "pt", "name": "teleop-day1"},
                   content=(tmp_path / "teleop.parquet").read_bytes())
        assert r.status_code == 201, r.text
        station = c.post("/keys", json={"name": "station-3", "scopes": ["upload", "read"]}).json()["key"]
    env = {**service.env, "E4P_URL": service.url, "E4P_API_KEY": ADMIN}
    for key, says in ((ADMIN, "project 'atx' holds datasets the demo did not make (teleop-day1)"),
                      (station, "takes an admin key; this key ('station-3') has read, upload")):
        r = subprocess.run([sys.executable, "-m", "app.cli", "demo", "--project", "atx"], cwd=ROOT,
                           env={**env, "E4P_API_KEY": key}, capture_output=True, text=True, timeout=120)
        assert r.returncode == 1 and says in r.stderr and "Traceback" not in r.stderr, r.stderr
    with service.client() as c:
        assert [d["name"] for d in c.get("/projects/atx/datasets").json()] == ["teleop-day1"]
        assert c.get("/jobs").json() == []


def test_ctrl_c_stops_the_demo_saying_its_jobs_go_on(service):
    from ..helpers import wait_until

    service.start_server(workers=0)  # its diagnoses stay queued: the demo waits on them
    env = {**service.env, "E4P_URL": service.url, "E4P_API_KEY": ADMIN}
    p = subprocess.Popen([sys.executable, "-m", "app.cli", "demo", "--project", "d"], cwd=ROOT, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    with service.client() as c:
        wait_until(lambda: len(c.get("/jobs", params={"project": "d"}).json()) == 2, 120, "the demo's diagnoses")
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=30)
        assert p.returncode == 130 and "Traceback" not in err, err
        assert ("e4p: stopped the demo; the jobs it queued go on (e4p jobs d lists them, e4p cancel ID stops one), "
                "and e4p demo again reuses its data and boundaries") in err
        assert {j["status"] for j in c.get("/jobs", params={"project": "d"}).json()} == {"queued"}


def test_demo_episode_counts_are_three_and_whole():
    for bad in ("30,10", "30,x,10", "30,0,10"):
        r = subprocess.run([sys.executable, "-m", "app.cli", "demo", "--episodes", bad], cwd=ROOT,
                           capture_output=True, text=True, timeout=60, env={**os.environ, "E4P_API_KEY": "k"})
        assert r.returncode == 2 and "--episodes takes" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_the_verdict_claims_a_difference_only_where_the_intervals_are_apart():
    from app.demo import verdict

    def table(e, n):
        return {"runs": [{"admission": a, "success_rate": r, "evaluations": {"simulator": {"ci_low": lo, "ci_high": hi}}}
                         for a, (r, lo, hi) in (("native", n), ("e4p", e))]}

    assert verdict(table((0.6, 0.53, 0.67), (0.3, 0.24, 0.37))).startswith("ε4P beat native co-training here")
    assert verdict(table((0.2, 0.15, 0.26), (0.5, 0.43, 0.57))).startswith("native co-training beat ε4P here")
    said = verdict(table((0.155, 0.111, 0.212), (0.175, 0.129, 0.234)))  # the demo's own run, 200 episodes each
    assert said == ("no difference these episodes can resolve (the intervals overlap): ε4P 0.155 [0.111, 0.212], "
                    "native 0.175 [0.129, 0.234]")
