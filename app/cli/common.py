"""What every `e4p` command shares: the typer apps the commands register on, the options
the station commands take alike, and the call to the server that turns its refusals into
a message and an exit status."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

# markdown: a docstring's paragraph reflows to the terminal, where rich's mode kept the source's line breaks
# (help paragraphs broken mid-line at 80 columns)
cli = typer.Typer(name="e4p", help="ε4P as a service", no_args_is_help=True, add_completion=False,
                  rich_markup_mode="markdown", pretty_exceptions_enable=False)
keys_cli = typer.Typer(help="Manage API keys in the database (run on the server machine).", no_args_is_help=True)
projects_cli = typer.Typer(help="Projects: the action and context columns and the chunk horizon their data shares.",
                           no_args_is_help=True)
datasets_cli = typer.Typer(help="A project's uploaded datasets.", no_args_is_help=True)
runs_cli = typer.Typer(help="Training runs: list, compare, download, delete.", no_args_is_help=True)
sim_cli = typer.Typer(help="The simulated precision benchmark (e4p.sim).", no_args_is_help=True)


def _version(shown: bool) -> None:
    if shown:
        from e4p import __version__

        print(f"e4p {__version__}")
        raise typer.Exit()


@cli.callback()
def _options(version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                                   help="print this e4p's version and exit (the server's: GET "
                                                        "/healthz)")] = False) -> None:
    pass


cli.add_typer(keys_cli, name="keys")
cli.add_typer(projects_cli, name="projects")
cli.add_typer(datasets_cli, name="datasets")
cli.add_typer(runs_cli, name="runs")
cli.add_typer(sim_cli, name="sim")

JsonOpt = Annotated[bool, typer.Option("--json", help="print JSON instead of a table")]


UrlOpt = Annotated[Optional[str], typer.Option("--url", help="server address (else E4P_URL or the config file)")]
KeyOpt = Annotated[Optional[str], typer.Option("--key", help="API key (else E4P_API_KEY or the config file)")]


YesOpt = Annotated[bool, typer.Option("--yes", help="do not ask")]
# a listing's project, as every other station command takes it (`e4p jobs atx`), or as --project
ProjectArg = Annotated[Optional[str], typer.Argument(help="only this project's", show_default=False)]
ProjectOpt = Annotated[Optional[str], typer.Option("--project", help="the same as PROJECT", show_default=False)]


def one_project(arg: str | None, opt: str | None) -> str | None:
    if arg is not None and opt is not None and arg != opt:
        print(f"e4p: two projects given ({arg!r} and --project {opt!r}); give one", file=sys.stderr)
        raise typer.Exit(2)
    return arg if arg is not None else opt


def delete_asking(url, key, yes: bool, fetch, question, delete, what: str) -> None:
    """The CLI's deletions: read what is to go (a misspelt id fails here, before the question),
    ask unless --yes (no terminal to answer: aborted, nothing deleted), delete, say so."""
    with connect(url, key) as c:
        thing = call(lambda: fetch(c))
        if not yes:
            typer.confirm(question(thing), abort=True)
        call(lambda: delete(c))
    print(f"e4p: deleted {what}" + (f" of project {thing['project']!r}" if "project" in thing else ""))


def connect(url: str | None, key: str | None):
    from e4p.client import Client

    cfg: dict = {}
    path = Path(os.environ.get("E4P_CONFIG", Path.home() / ".config" / "e4p" / "config.json"))
    if path.exists():
        try:
            cfg = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            print(f"e4p: cannot read the config file {path}: {e}; it holds JSON such as "
                  '{"url": "http://host:8000", "api_key": "..."}', file=sys.stderr)
            raise typer.Exit(2) from None
        if not isinstance(cfg, dict):
            print(f"e4p: the config file {path} holds {type(cfg).__name__}, not an object such as "
                  '{"url": "http://host:8000", "api_key": "..."}', file=sys.stderr)
            raise typer.Exit(2)
    url = url or os.environ.get("E4P_URL") or cfg.get("url") or "http://127.0.0.1:8000"
    key = key or os.environ.get("E4P_API_KEY") or cfg.get("api_key")
    if not key:
        print("e4p: no API key: pass --key, set E4P_API_KEY, or put api_key in " + str(path), file=sys.stderr)
        raise typer.Exit(2)
    return Client(url, key)


def call(fn):
    """Call the server; print its message (or why a local file failed) and exit 1 when it refuses."""
    from e4p.client import E4PError

    try:
        return fn()
    except E4PError as e:
        print(f"e4p: {e}", file=sys.stderr)
        raise typer.Exit(1)
    except OSError as e:  # a file to upload that cannot be read (or vanished while it went up)
        print(f"e4p: {e.strerror or e}" + (f": {e.filename}" if e.filename else ""), file=sys.stderr)
        raise typer.Exit(1)


def emit(obj, as_json: bool, show) -> None:
    """`obj` as JSON with --json, else as `show` lays it out for a terminal."""
    if as_json:
        print(json.dumps(obj, indent=2))
    else:
        show(obj)


def parse_ids(text: str, option: str, example: str = "3,4") -> list[int]:
    """Comma-separated whole numbers (ids, counts), or exit 2 saying what the option takes."""
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        print(f"e4p: {option} takes comma-separated whole numbers, e.g. {example}; got {text!r}", file=sys.stderr)
        raise typer.Exit(2) from None


def latest_diagnosis(c, project: str, source: str) -> dict | None:
    """The project's newest diagnose_pm (diagnose_tm) job, if it has one."""
    latest = c.jobs(project, kind=f"diagnose_{source}", limit=1)
    return latest[0] if latest else None
