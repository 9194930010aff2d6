"""A station's jobs: `jobs`, `job`, `workers`, `cancel`, and the commands that queue them:
`diagnose`, `boundaries` (what the diagnoses found), `train` and `evaluate`."""

from __future__ import annotations

import json
import sys
import time
from typing import Annotated, Literal, Optional

import typer

from ..terminal import cell, record, table
from .common import (
    JsonOpt, KeyOpt, ProjectArg, ProjectOpt, UrlOpt, call, cli, connect, emit, latest_diagnosis, one_project,
    parse_ids)


JOB_COLUMNS = ["id", "project", "kind", "status", "progress", "message", "attempts"]


def _job_record(j: dict, title: str) -> None:
    """A job's fields, then the params it ran with and its result's, one line each (the boundary or run
    it made, its figures): a part too long for a line (a diagnosis's curve, a run's time histograms) says
    it is in --json. Without its params, what a job had been asked to do (steps, admission, seed) was in
    --json alone."""
    shown = {}
    for part in ("params", "result"):
        got = j.get(part) or {}
        for k, v in (got.items() if isinstance(got, dict) else [("value", got)]):  # a plugin's own
            if part == "params" and v in (None, {}, []):
                continue  # a default left to the run (source_weights: by dataset size), no boundaries used
            text = cell(v, k)
            shown[f"{part}.{k}"] = text if len(text) <= 120 else f"({len(v)} entries: e4p job {j['id']} --json)"
    record({**j, **shown}, JOB_COLUMNS + ["error"] + list(shown), title)


def _say_no_worker(what: str) -> None:
    print(f"e4p: no worker is running: {what} wait until one starts (e4p worker)", file=sys.stderr)


@cli.command()
def jobs(project: ProjectArg = None, project_opt: ProjectOpt = None,
         status: Annotated[Optional[str], typer.Option(help="queued, running, succeeded, failed or cancelled")] = None,
         kind: Annotated[Optional[str], typer.Option(help="e.g. diagnose_pm, train")] = None,
         watch: Annotated[bool, typer.Option(help="refresh every 2 s until interrupted")] = False,
         url: UrlOpt = None, key: KeyOpt = None, as_json: JsonOpt = False) -> None:
    """List jobs, newest first."""
    project = one_project(project, project_opt)
    with connect(url, key) as c:
        while True:
            rows = call(lambda: c.jobs(project, status, kind))
            if watch and not as_json:
                print("\x1b[2J\x1b[H", end="")
            emit(rows, as_json, lambda r: table(r, JOB_COLUMNS, "jobs", empty="no jobs" + "".join(
                f" {w} {v}" for w, v in (("in", project), ("of kind", kind), ("with status", status)) if v)))
            queued = sum(j["status"] == "queued" for j in rows)
            if queued and not as_json and call(c.healthz).get("workers") == 0:
                _say_no_worker(f"the {queued} queued job(s)")
            if not watch:
                return
            time.sleep(2)


@cli.command()
def job(job_id: int, url: UrlOpt = None, key: KeyOpt = None, as_json: JsonOpt = False) -> None:
    """One job, with its result."""
    with connect(url, key) as c:
        j = call(lambda: c.job(job_id))
    _show_job(j, as_json, f"job {job_id}")


@cli.command()
def workers(url: UrlOpt = None, key: KeyOpt = None, as_json: JsonOpt = False) -> None:
    """The worker processes the server has seen, alive or when last seen (an admin key on every project)."""
    with connect(url, key) as c:
        rows = call(c.workers)
    emit(rows, as_json, lambda r: table(r, ["id", "host", "pid", "alive", "kinds", "job_id", "started_at",
                                            "seen_at"], "workers"))
    if not as_json and not any(w["alive"] for w in rows):
        _say_no_worker("queued jobs")


@cli.command()
def cancel(job_id: int, url: UrlOpt = None, key: KeyOpt = None, as_json: JsonOpt = False) -> None:
    """Cancel a job: a queued one never starts, a running one stops within seconds."""
    with connect(url, key) as c:
        j = call(lambda: c.cancel(job_id))
    emit(j, as_json, lambda x: record(x, JOB_COLUMNS, f"job {job_id}"))


def _param_opt(example: str):
    """The -p option, with an example of the command's own kind (evaluate's showed train's source_weights)."""
    return Annotated[Optional[list[str]], typer.Option(
        "--param", "-p", help=f"any other param of the job kind (docs/jobs.md), key=value, the value as JSON when "
                              f"it parses: {example}")]


DiagnoseParamOpt = _param_opt("-p seed=1 -p n_bootstrap=1000 (pm: -p steps=2000 -p repeats=4; tm: -p train_steps=4000)")
TrainParamOpt = _param_opt("-p batch_size=128 -p 'source_weights={\"pt\": 0.7, \"pm\": 0.3}'")
EvaluateParamOpt = _param_opt("-p n_chunks=4096 -p steps=20")


def _json_or_word(v: str):
    """A param's value as given on the command line: JSON when it parses, else the bare word (time_law=beta)."""
    try:
        return json.loads(v)
    except json.JSONDecodeError:
        return v


def _params(pairs: list[str] | None) -> dict:
    out = {}
    for pair in pairs or []:
        k, sep, v = pair.partition("=")
        if not sep or not k:
            print(f"e4p: --param takes key=value, got {pair!r}", file=sys.stderr)
            raise typer.Exit(2)
        out[k] = _json_or_word(v)
    return out


def _show_job(j: dict, as_json: bool, title: str) -> None:
    """A job's record, then what it warns of: `e4p job N` showed a diagnosis's t_tm = 1 without the
    warning that its curves never crossed, which only `--wait` at submission printed."""
    emit(j, as_json, lambda x: _job_record(x, title))
    if not as_json:  # a diagnosis's warnings (a classifier that never beat chance, pm on another scale)
        for w in ((j.get("result") or {}).get("curve") or {}).get("warnings", []):
            print(f"warning: {w}")
        for source, why in ((j.get("params") or {}).get("left_out") or {}).items():
            print(f"note: {source} left out of the run: {why}")  # a run trained without it
        for why in ((j.get("params") or {}).get("stale") or {}).values():
            print(f"warning: {why}")


def _submit_and_maybe_wait(c, submit, wait: bool, as_json: bool, title: str) -> None:
    j = call(submit)
    if wait:
        try:
            j = call(lambda: c.wait(j))
        except KeyboardInterrupt:  # Ctrl-C stops the waiting, not the job: which one it was, and how to reach it
            print(f"\ne4p: stopped waiting; {j['kind']} job {j['id']} goes on without it (e4p job {j['id']} shows "
                  f"it, e4p cancel {j['id']} stops it)", file=sys.stderr)
            raise typer.Exit(130) from None
    _show_job(j, as_json, title)
    if wait and j["status"] != "succeeded":
        raise typer.Exit(1)


@cli.command()
def diagnose(project: str, which: Annotated[Literal["pm", "tm"], typer.Argument(help="pm or tm")] = "pm",
             param: DiagnoseParamOpt = None, wait: bool = False, url: UrlOpt = None, key: KeyOpt = None,
             as_json: JsonOpt = False) -> None:
    """Queue diagnose_pm or diagnose_tm (and with --wait, follow it to the end)."""
    params = _params(param)
    with connect(url, key) as c:
        kind = f"diagnose_{which}"
        _submit_and_maybe_wait(c, lambda: c.submit(project, kind, params), wait, as_json, kind)


@cli.command()
def boundaries(project: str, url: UrlOpt = None, key: KeyOpt = None, as_json: JsonOpt = False) -> None:
    """The current t_pm and t_tm with their intervals."""
    with connect(url, key) as c:
        b = call(lambda: c.boundaries(project))
        # a missing boundary's table row was blank: say what is on its way, what went wrong, or what to run
        missing = {k: _missing_boundary(c, project, k) for k, v in b.items() if v is None and not as_json}
    rows = [{"boundary": k, **(v or {"value": "none"})} for k, v in b.items()]

    def show(_):
        table(rows, ["boundary", "value", "ci_low", "ci_high", "stale", "job_id", "computed_at"], project)
        for r in rows:
            if r.get("stale_reason"):
                print(f"{r['boundary']}: stale: {r['stale_reason']}")
            for w in r.get("warnings") or []:
                print(f"warning: {r['boundary']}: {w}")
        for k, why in missing.items():
            print(f"{k}: none yet: {why}")
    emit(b, as_json, show)


def _missing_boundary(c, project: str, boundary: str) -> str:
    """Why a project has no t_pm (t_tm): its latest diagnosis is on its way, or failed and why, or never ran."""
    source = boundary.removeprefix("t_")
    last = call(lambda: latest_diagnosis(c, project, source))
    if last and last["status"] in ("queued", "running"):
        return f"diagnose_{source} job {last['id']} is {last['status']} (e4p job {last['id']})"
    if last and last["status"] == "failed":
        why = (last.get("error") or last.get("message") or "").strip().splitlines()
        return (f"diagnose_{source} job {last['id']} failed" + (f": {why[0]}" if why else "")
                + f" (e4p job {last['id']})")
    needs = "pt and pm datasets" if source == "pm" else "a pt dataset"
    return f"queue its diagnosis with `e4p diagnose {project} {source}` (it needs {needs})"


@cli.command()
def train(project: str,
          admission: Annotated[str, typer.Option(
              help="e4p, native, opposite, or each source's window as JSON: '{\"pt\": [0, 1], \"pm\": [0.6, 1]}' "
                   "(trains the sources it names)")
          ] = "e4p",
          steps: int = 2000, seed: int = 0,
          sources: Annotated[Optional[str], typer.Option(help="comma-separated, e.g. pt,pm")] = None,
          nproc: int = 1, param: TrainParamOpt = None, wait: bool = False, url: UrlOpt = None, key: KeyOpt = None,
          as_json: JsonOpt = False) -> None:
    """Queue a training run with ε4P ('e4p'), 'native', 'opposite' or explicit admission windows."""
    # -p overrides an option of the same name, --admission included, as it does the job's other params
    params = {"admission": _json_or_word(admission), "steps": steps, "seed": seed, "nproc": nproc,
              **({"sources": sources.split(",")} if sources else {}), **_params(param)}
    with connect(url, key) as c:
        _submit_and_maybe_wait(c, lambda: c.submit(project, "train", params), wait, as_json, "train")


@cli.command()
def evaluate(project: str, run_id: int,
             simulator: Annotated[Optional[str], typer.Option(
                 help="closed-loop success on an e4p.sim task (insert, coarse or plug) instead of the offline "
                      "action error")] = None,
             episodes: Annotated[Optional[int], typer.Option(help="closed-loop episodes (with --simulator)")] = None,
             datasets: Annotated[Optional[str], typer.Option(
                 help="offline: comma-separated pt dataset ids to score on, every episode of them (default: "
                      "the pt episodes the run's training held out)")] = None,
             param: EvaluateParamOpt = None, wait: bool = False, url: UrlOpt = None, key: KeyOpt = None,
             as_json: JsonOpt = False) -> None:
    """Queue an evaluation of a run: offline action error, or closed-loop success in the simulator.

    Offline, on the pt episodes the run held out (or on the pt datasets named)."""
    if simulator is None and episodes is not None:
        print("e4p: --episodes needs --simulator", file=sys.stderr)
        raise typer.Exit(2)
    if simulator is not None and datasets is not None:
        print("e4p: give --simulator or --datasets, not both", file=sys.stderr)
        raise typer.Exit(2)
    params: dict = {}
    if simulator is not None:
        params["simulator"] = {"task": simulator, **({"episodes": episodes} if episodes is not None else {})}
    if datasets is not None:
        params["dataset_ids"] = parse_ids(datasets, "--datasets")
    params.update(_params(param))  # n_chunks, steps, seed, or a whole simulator spec: there was no way to give them
    with connect(url, key) as c:
        _submit_and_maybe_wait(c, lambda: c.evaluate(project, run_id, **params), wait, as_json, "evaluate")
