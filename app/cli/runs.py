"""A station's training runs: `runs list`, `runs checkpoint`, `runs delete`, `runs compare`,
and `admission`, the windows to train with."""

from __future__ import annotations

import json
import sys
from typing import Annotated, Optional

import typer

from ..terminal import success, table
from .common import (
    JsonOpt, KeyOpt, ProjectArg, ProjectOpt, UrlOpt, YesOpt, call, cli, connect, delete_asking, emit,
    one_project, runs_cli)


@runs_cli.command("list")
def runs_list(project: ProjectArg = None, project_opt: ProjectOpt = None, url: UrlOpt = None, key: KeyOpt = None,
              as_json: JsonOpt = False) -> None:
    """Training runs (and t_tm probes), newest first: windows, status, step; in a project, with their
    validation loss and latest evaluations (as `runs compare` gives them), to find the one to compare."""
    project = one_project(project, project_opt)
    columns = ["id", "project", "purpose", "status", "admission", "windows", "step"]
    warnings = []
    with connect(url, key) as c:
        rows = call(lambda: c.runs(project))
        if project and rows and not as_json:
            both = call(lambda: c.compare(project, [x["id"] for x in rows]))
            compared, warnings = both["runs"], both.get("warnings", [])  # the runs in the order asked
            # a probe's purpose beside its admission, the project as the title: room on 80 columns for the figures
            rows = [{**r, "admission": r["admission"] + (" (probe)" if r["purpose"] == "probe" else ""),
                     "final_val_loss": f["final_val_loss"], "action_mse": f["action_mse"],
                     "success": success(f["evaluations"].get("simulator"))} for r, f in zip(rows, compared)]
            columns = ["id", "status", "admission", "windows", "step", "final_val_loss", "action_mse", "success"]
    emit(rows, as_json, lambda r: table(r, columns, project or "runs",
                                        empty=f"no runs in {project} yet: e4p train {project}" if project
                                        else "no runs yet"))
    _warn(warnings)  # figures side by side that do not compare, as `runs compare` says of them


@runs_cli.command("checkpoint")
def runs_checkpoint(run_id: int, out: Annotated[Optional[str], typer.Option(
                        "--out", help="the file to write, or a folder for run-ID.safetensors (default: here)")] = None,
                    url: UrlOpt = None, key: KeyOpt = None) -> None:
    """Download a run's policy (safetensors), checked against the server's SHA-256."""
    dest = out or f"run-{run_id}.safetensors"  # a str: its trailing slash says a folder
    with connect(url, key) as c:
        path = call(lambda: c.checkpoint(run_id, dest))
    print(f"e4p: run {run_id}'s policy written to {path} ({path.stat().st_size:,} bytes); "
          "load it with e4p.policy.FlowPolicy.load")


@runs_cli.command("delete")
def runs_delete(run_id: int, yes: YesOpt = False, url: UrlOpt = None, key: KeyOpt = None) -> None:
    """Delete a run, its loss curve, evaluations and checkpoint (admin key); refused while a job uses it."""
    delete_asking(url, key, yes, lambda c: c.run(run_id),
                  lambda r: f"delete {r['admission']} {r['purpose']} run {run_id} ({r['status']}, step {r['step']}) "
                            f"of project {r['project']!r}, with its checkpoint?",
                  lambda c: c.delete_run(run_id), f"run {run_id}")


@runs_cli.command("compare")
def runs_compare(project: str, run_ids: list[int], url: UrlOpt = None, key: KeyOpt = None,
                 as_json: JsonOpt = False) -> None:
    """Runs side by side: windows, π, final losses, evaluation."""
    with connect(url, key) as c:
        compared = call(lambda: c.compare(project, run_ids))
    # a closed-loop success rate with its 95% interval and episodes: "0" beside "0.005" claimed a difference
    # that 200 episodes cannot resolve, which the interval shows
    rows = [{**r, "success": success(r["evaluations"].get("simulator"))} for r in compared["runs"]]
    emit(compared, as_json, lambda _: table(rows, ["run_id", "admission", "windows", "pi", "final_val_loss",
                                                   "action_mse", "success"], f"{project}: runs compared"))
    if not as_json:
        _warn(compared.get("warnings", []))


def _warn(warnings: list[str]) -> None:
    for w in warnings:
        print(f"e4p: warning: {w}", file=sys.stderr)


@cli.command("admission")
def admission_cmd(project: str,
                  format: Annotated[str, typer.Option("--format", help="json, lerobot, openpi or openpi-jax")] = "json",
                  url: UrlOpt = None, key: KeyOpt = None) -> None:
    """The windows to train with, or a snippet for a LeRobot or openpi (PyTorch or JAX) training config."""
    with connect(url, key) as c:
        out = call(lambda: c.admission(project, format))
    print(json.dumps(out, indent=2) if format == "json" else out)
