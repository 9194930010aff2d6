"""A station's projects and datasets: `projects`, `datasets` and `upload`."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Annotated, Literal, Optional

import typer

from ..terminal import record, table
from .common import (
    JsonOpt, KeyOpt, ProjectOpt, UrlOpt, YesOpt, call, cli, connect, datasets_cli, delete_asking, emit,
    latest_diagnosis, projects_cli)


PROJECT_COLUMNS = ["name", "action_key", "context_keys", "action_horizon", "sigma", "n_flow_times", "auto_diagnose"]
DATASET_COLUMNS = ["id", "source", "name", "n_episodes", "n_frames", "fps", "size_bytes", "tasks",
                   "created_at"]  # the project is the table's title


ActionKeyOpt = Annotated[Optional[str], typer.Option(help="the action column (a new project's: action)")]
ContextKeysOpt = Annotated[Optional[str], typer.Option(
    help="comma-separated context columns, '' for none (a new project's: observation.state); task_index joins "
         "by itself where the data has it")]
HorizonOpt = Annotated[Optional[int], typer.Option(help="frames per action chunk (a new project's: 50)")]
SigmaOpt = Annotated[Optional[float], typer.Option(help="the AUC tolerance that sets t_pm (a new project's: 0.05)")]
FlowTimesOpt = Annotated[Optional[int], typer.Option(help="flow times in the curves (a new project's: 24)")]
AutoDiagnoseOpt = Annotated[Optional[bool], typer.Option(
    help="uploads queue the diagnoses they call for (a new project's: yes)")]


def _project_settings(action_key, context_keys, action_horizon, sigma, n_flow_times, auto_diagnose) -> dict:
    """The settings given on the command line (None: not given)."""
    keys = None if context_keys is None else [k.strip() for k in context_keys.split(",") if k.strip()]
    given = {"action_key": action_key, "context_keys": keys, "action_horizon": action_horizon, "sigma": sigma,
             "n_flow_times": n_flow_times, "auto_diagnose": auto_diagnose}
    return {k: v for k, v in given.items() if v is not None}


@projects_cli.command("create")
def projects_create(name: str, action_key: ActionKeyOpt = None, context_keys: ContextKeysOpt = None,
                    action_horizon: HorizonOpt = None, sigma: SigmaOpt = None, n_flow_times: FlowTimesOpt = None,
                    auto_diagnose: AutoDiagnoseOpt = None, url: UrlOpt = None, key: KeyOpt = None,
                    as_json: JsonOpt = False) -> None:
    """Create a project (admin key); what is not given takes the server's default."""
    given = _project_settings(action_key, context_keys, action_horizon, sigma, n_flow_times, auto_diagnose)
    with connect(url, key) as c:
        p = call(lambda: c.create_project(name, **given))
    emit(p, as_json, lambda x: record(x, PROJECT_COLUMNS, "project"))


@projects_cli.command("update")
def projects_update(name: str, action_key: ActionKeyOpt = None, context_keys: ContextKeysOpt = None,
                    action_horizon: HorizonOpt = None, sigma: SigmaOpt = None, n_flow_times: FlowTimesOpt = None,
                    auto_diagnose: AutoDiagnoseOpt = None, url: UrlOpt = None, key: KeyOpt = None,
                    as_json: JsonOpt = False) -> None:
    """Change a project's settings (admin key): σ, the flow-time grid and auto_diagnose at any time (a new σ
    marks t_pm stale); the columns and the horizon while it has no dataset."""
    given = _project_settings(action_key, context_keys, action_horizon, sigma, n_flow_times, auto_diagnose)
    if not given:
        print("e4p: nothing to change: give a setting, e.g. --sigma 0.03 (e4p projects update --help)",
              file=sys.stderr)
        raise typer.Exit(2)
    with connect(url, key) as c:
        p = call(lambda: c.update_project(name, **given))
    emit(p, as_json, lambda x: record(x, PROJECT_COLUMNS, "project"))


@projects_cli.command("list")
def projects_list(url: UrlOpt = None, key: KeyOpt = None, as_json: JsonOpt = False) -> None:
    """The projects this key may see."""
    with connect(url, key) as c:
        rows = call(c.projects)
    emit(rows, as_json, lambda r: table(r, PROJECT_COLUMNS, "projects", empty="no projects this key may see: an "
                                        "admin key makes one with e4p projects create NAME"))


@projects_cli.command("delete")
def projects_delete(name: str, yes: YesOpt = False, url: UrlOpt = None, key: KeyOpt = None) -> None:
    """Delete a project with its datasets, jobs, boundaries and runs (admin key); cancel its jobs first."""
    delete_asking(url, key, yes, lambda c: {**c.project(name), "datasets": len(c.datasets(name))},
                  lambda p: f"delete project {name!r} with its {p['datasets']} dataset(s), jobs, boundaries and runs?",
                  lambda c: c.delete_project(name), f"project {name!r}")


def _notes(dataset: dict) -> None:
    """What the server noted of a dataset: a frame rate it could not read, short episodes."""
    for note in dataset["stats"].get("notes", []):
        print(f"note: {note}")


@datasets_cli.command("list")
def datasets_list(project: str, source: Annotated[Optional[Literal["pt", "pm", "tm"]], typer.Option()] = None,
                  url: UrlOpt = None, key: KeyOpt = None, as_json: JsonOpt = False) -> None:
    """A project's datasets, oldest first."""
    with connect(url, key) as c:
        rows = call(lambda: c.datasets(project, source))
    emit(rows, as_json, lambda r: table(r, DATASET_COLUMNS, f"{project}: datasets", empty=(
        f"no {source + ' ' if source else ''}datasets in {project} yet: e4p upload {project} FILE "
        f"--source {source or 'pt'}")))


@datasets_cli.command("show")
def datasets_show(dataset_id: int, url: UrlOpt = None, key: KeyOpt = None, as_json: JsonOpt = False) -> None:
    """One dataset: its episodes, features and per-dimension action statistics."""
    with connect(url, key) as c:
        d = call(lambda: c.dataset(dataset_id))

    def show(d):
        record(d, DATASET_COLUMNS[:3] + ["format"] + DATASET_COLUMNS[3:] + ["sha256"],
               f"dataset {dataset_id} of {d['project']}")
        if any(t["task"] for t in d["tasks"]):  # LeRobot's names for the numbers the policy is given
            table([{"index": t["task_index"], **t} for t in d["tasks"]], ["index", "task", "episodes"], "tasks")
        table([{"feature": k, **v} for k, v in d["features"].items()], ["feature", "dtype", "shape"])
        st = d["stats"]["action_stats"]
        table([{"dim": i, **{k: st[k][i] for k in ("mean", "std", "min", "max")}} for i in range(len(st["mean"]))],
              ["dim", "mean", "std", "min", "max"], "action")
        _notes(d)
    emit(d, as_json, show)


@datasets_cli.command("delete")
def datasets_delete(dataset_id: int, yes: YesOpt = False, url: UrlOpt = None, key: KeyOpt = None) -> None:
    """Delete a dataset (admin key); the boundaries computed from it turn stale (and are diagnosed again
    where the project auto-diagnoses)."""
    delete_asking(url, key, yes, lambda c: c.dataset(dataset_id),
                  lambda d: f"delete {d['source']} dataset {dataset_id} ({d['name']!r}, {d['n_episodes']} episodes) "
                            f"of project {d['project']!r}?",
                  lambda c: c.delete_dataset(dataset_id), f"dataset {dataset_id}")


@cli.command()
def upload(where: Annotated[list[str], typer.Argument(
               metavar="[PROJECT] PATH...", show_default=False,
               help="the project (or give it as --project), then Parquet files, archives or dataset folders")],
           source: Annotated[Literal["pt", "pm", "tm"], typer.Option(
               help="pt precise target-task teleop, pm precision-mismatched same task, tm precise other task")],
           project_opt: ProjectOpt = None,
           name: Annotated[Optional[str], typer.Option(help="the dataset's name (one path only; default: "
                                                            "the file or folder name)")] = None,
           task_index: Annotated[Optional[int], typer.Option(
               min=0, help="the task these demos show: for a file without a task_index column (a UMI zarr "
                           "beside LeRobot data; pt and pm default to the project's pt task), or to renumber a "
                           "file's tasks from it (its lowest becomes this one)")] = None,
           resumable: bool = True, url: UrlOpt = None, key: KeyOpt = None, as_json: JsonOpt = False) -> None:
    """Upload dataset files or folders (a folder is packed on the fly), resumably, one after another.

    e4p upload atx day1/ day2/ --source pt. Each is checked to exist before any is sent, and the first
    refused stops the rest; the same bytes sent again return the dataset they made, so the same command
    run again after the fix makes no second copy of what went up."""
    project, paths = _upload_targets(where, project_opt)
    if name is not None and len(paths) > 1:
        raise typer.BadParameter(f"one name for {len(paths)} datasets: leave --name out (each is named for its "
                                 "file or folder) or upload them one by one", param_hint="--name")

    def show(d):
        record(d, ["id", "source", "name", "n_episodes", "n_frames", "fps", "size_bytes", "tasks", "sha256"],
               f"dataset {d['id']} of {d['project']}")
        _notes(d)

    done = []
    with connect(url, key) as c:
        for path in paths:
            try:
                ds = call(lambda: c.upload(path, project, source, name, task_index=task_index, resumable=resumable))
            except ValueError as e:  # a folder that is not a dataset, refused before anything is sent
                print(f"e4p: {e}", file=sys.stderr)
                raise typer.Exit(2) from None
            except KeyboardInterrupt:  # Ctrl-C exited 130 saying nothing of what became of the file
                kept = ("the same e4p upload again goes on from the bytes the server holds" if resumable else
                        "nothing of it is kept (--no-resumable): e4p upload again sends it whole")
                left = [p.name for p in paths[len(done) + 1:]]
                print(f"\ne4p: stopped uploading {path.name}; {kept}"
                      + (f" (not sent: {', '.join(left)})" if left else ""), file=sys.stderr)
                raise typer.Exit(130) from None
            done.append(ds)
            if not as_json:
                show(ds)
        if not as_json:
            _say_diagnoses_under_way(c, project)
    if as_json:
        emit(done if len(paths) > 1 else done[0], True, show)


def _upload_targets(where: list[str], project_opt: str | None) -> tuple[str, list[Path]]:
    """`e4p upload PROJECT PATH...`, as every other station command takes its project, or `e4p upload
    PATH... --project PROJECT`: with the project only as an option, `e4p upload atx pt.parquet` read atx
    as the file, and said that "path 'atx' does not exist". Every path is checked before any is sent."""
    given, paths = (None, where) if project_opt is not None else (where[0], where[1:])
    if not paths:
        raise typer.BadParameter(f"no project to upload {where[0]} to: e4p upload PROJECT {where[0]} --source …",
                                 param_hint="[PROJECT] PATH...")
    project = project_opt if project_opt is not None else given
    for path in paths:
        if not os.path.lexists(path):
            turned = given is not None and os.path.lexists(given)
            raise typer.BadParameter(f"path {path!r} does not exist" + (
                f" (the project comes first: e4p upload {path} {given})" if turned else
                " (with --project, every argument is a path)" if project_opt is not None and path == paths[0] else ""),
                param_hint="PATH")
    return project, [Path(p) for p in paths]


def _say_diagnoses_under_way(c, project: str) -> None:
    """After an upload: the diagnoses on their way (auto_diagnose queues them), which a station otherwise
    learnt of only by listing jobs. A key that may not read jobs (upload alone) is told nothing."""
    from e4p.client import E4PError

    try:
        pending = [j for j in (latest_diagnosis(c, project, s) for s in ("pm", "tm"))
                   if j and j["status"] in ("queued", "running")]
    except E4PError:
        return
    if pending:
        print("e4p: on their way: " + ", ".join(f"{j['kind']} job {j['id']} ({j['status']})" for j in pending)
              + f"; e4p jobs {project} --watch follows them", file=sys.stderr)
    for j in pending:  # what a queued one's message says beyond that it is queued: no live worker takes it
        if j["status"] == "queued" and j["message"] not in ("queued", "queued by auto_diagnose"):
            print(f"e4p: {j['kind']} job {j['id']} is {j['message']}", file=sys.stderr)
