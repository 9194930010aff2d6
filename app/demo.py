"""`e4p demo`: the five-minute tour against a running service, as a station would do it.

Generates simulated demonstrations of the three sources, uploads them,
diagnoses both boundaries, trains a native and an ε4P
run on all three, evaluates both in closed loop, and prints the comparison
and the dashboard link. Every step goes through the public API with the
given key, so what it shows is what any client sees.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from e4p.client import Client

from .terminal import cell

SIM_TRAIN = {"lr": 3e-3, "batch_size": 256, "val_fraction": 0.0}  # the benchmark's converged setting


def _probe_steps(c: Client, t_tm: dict) -> int | None:
    """The training steps of the probe policy behind a t_tm (None: a given run, or curves posted)."""
    if t_tm.get("job_id") is None:
        return None
    params = c.job(t_tm["job_id"])["params"]
    return None if params.get("run_id") is not None else params.get("train_steps")


def _diagnose(c: Client, project: str, probe_steps: int, say) -> dict:
    """Both boundaries, diagnosing what is missing or stale (a re-run reuses them, but not a t_tm
    whose probe was trained for another number of steps: `--steps 500` then the default would
    compare 3000-step runs with a boundary read off a 500-step policy)."""
    b = c.boundaries(project)
    jobs = []
    if b["t_pm"] is None or b["t_pm"]["stale"]:
        jobs.append(c.diagnose(project, "pm"))
    tm = b["t_tm"]
    if tm is None or tm["stale"] or _probe_steps(c, tm) not in (None, probe_steps):
        # the reliance probe reads a pt-only policy trained with the same budget as the demo's runs
        jobs.append(c.diagnose(project, "tm", train_steps=probe_steps))
    for j in jobs:
        say(f"diagnosing: {j['kind']} (job {j['id']})")
        c.wait(j, check=True)
    return c.boundaries(project)


class DemoRefused(Exception):
    """The demo cannot run with this key, or in this project; nothing was uploaded."""


def _check_may_run(c: Client, project: str) -> bool:
    """Refuse before anything is uploaded: the demo queues jobs (an admin's), and it trains on every
    dataset of its project, so a lab's own project would get simulated demos mixed into its data
    and runs trained on both. Returns whether the project exists."""
    me = c.request("GET", "/whoami").json()
    if "admin" not in me["scopes"]:
        raise DemoRefused(f"the demo creates a project and queues jobs, which takes an admin key; this key "
                            f"({me['name']!r}) has {', '.join(me['scopes'])}")
    if not any(p["name"] == project for p in c.projects()):
        return False
    theirs = sorted({d["name"] for d in c.datasets(project)} - {f"sim-{s}" for s in ("pt", "pm", "tm")})
    if theirs:
        raise DemoRefused(f"project {project!r} holds datasets the demo did not make ({', '.join(theirs[:3])}"
                            f"{', …' if len(theirs) > 3 else ''}): the demo would upload simulated demos into "
                            "it and train on all of them; give it a project of its own (--project NAME)")
    return True


def run_demo(c: Client, *, project: str = "demo", steps: int = 3000, episodes: tuple[int, int, int] = (30, 10, 10),
             eval_episodes: int = 200, seed: int = 0, say=print) -> dict:
    from e4p.sim import write_demonstrations

    t0 = time.monotonic()
    if not _check_may_run(c, project):
        c.create_project(project, action_horizon=16, auto_diagnose=False)
        say(f"created project {project!r} (action chunks of 16)")
    with tempfile.TemporaryDirectory(prefix="e4p-demo-") as tmp:
        for source, n, conditions in zip(("pt", "pm", "tm"), episodes, ("narrow", "full", "full")):
            path = write_demonstrations(Path(tmp) / f"{source}.zip", source=source, episodes=n, seed=seed + 1,
                                        conditions=conditions, format="lerobot-zip")
            ds = c.upload(path, project, source, f"sim-{source}", progress=False)
            say(f"uploaded {source}: {ds['n_episodes']} episodes, {ds['n_frames']} frames (dataset {ds['id']})")
    b = _diagnose(c, project, steps, say)
    say(f"t_pm = {b['t_pm']['value']:.3f} [{b['t_pm']['ci_low']:.3f}, {b['t_pm']['ci_high']:.3f}]   "
        f"t_tm = {b['t_tm']['value']:.3f} [{b['t_tm']['ci_low']:.3f}, {b['t_tm']['ci_high']:.3f}]")
    for kind in ("t_pm", "t_tm"):  # what the diagnostics could not vouch for, before runs are built on it
        for w in b[kind]["warnings"]:
            say(f"warning: {kind}: {w}")
    runs = {}
    jobs = {a: c.train(project, a, steps=steps, seed=seed, **SIM_TRAIN) for a in ("native", "e4p")}
    for a, j in jobs.items():
        windows = cell(j["params"]["windows"], "windows")  # as the table below gives them, where it was JSON
        say(f"training {a} on pt+pm+tm ({steps} steps, job {j['id']}, windows {windows})")
    for a, j in jobs.items():
        runs[a] = c.wait(j, check=True)["result"]["run_id"]
    evals = {a: c.evaluate(project, r, simulator={"task": "insert", "episodes": eval_episodes, "seed": seed})
             for a, r in runs.items()}
    for e in evals.values():
        c.wait(e, check=True)
    table = c.compare(project, list(runs.values()))
    return {"project": project, "boundaries": b, "runs": runs, "compare": table, "verdict": verdict(table),
            "elapsed_s": round(time.monotonic() - t0, 1)}


def verdict(table: dict) -> str:
    """What the two closed-loop success rates say, and no more than their 95% intervals allow:
    a difference only where the intervals do not overlap (conservative, as two intervals are)."""
    by = {r["admission"]: (r["success_rate"], r["evaluations"]["simulator"]) for r in table["runs"]}
    (e, ev), (n, nv) = by["e4p"], by["native"]
    rates = f"ε4P {e:.3f} [{ev['ci_low']:.3f}, {ev['ci_high']:.3f}], native {n:.3f} [{nv['ci_low']:.3f}, {nv['ci_high']:.3f}]"
    if ev["ci_low"] > nv["ci_high"]:
        return f"ε4P beat native co-training here: {rates}"
    if ev["ci_high"] < nv["ci_low"]:
        return f"native co-training beat ε4P here: {rates}"
    return f"no difference these episodes can resolve (the intervals overlap): {rates}"
