"""The `e4p` command.

Running the service: `serve`, `worker`, `upgrade`, `keys` (these act on the
database directly). A station's commands, over HTTP through `e4p.client`:
`projects`, `datasets`, `upload`, `jobs`, `job`, `cancel`, `diagnose`, `boundaries`,
`train`, `evaluate`, `runs`, `admission`. The server address and key come from --url/--key, else E4P_URL /
E4P_API_KEY, else the config file (E4P_CONFIG, default ~/.config/e4p/config.json,
`{"url": ..., "api_key": ...}`). Tables in a terminal; `--json` for scripts.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Annotated, Literal, Optional

import typer

from .settings import get_settings
from .terminal import cell, record, table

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
cli.add_typer(keys_cli, name="keys")
cli.add_typer(projects_cli, name="projects")
cli.add_typer(datasets_cli, name="datasets")
cli.add_typer(runs_cli, name="runs")
cli.add_typer(sim_cli, name="sim")

JsonOpt = Annotated[bool, typer.Option("--json", help="print JSON instead of a table")]


# ---------------------------------------------------------------- running the service

def _upgrade(settings) -> None:
    """Upgrade the database to the latest migration, or exit 1 naming the data folder or the
    database and why it cannot be used: a wrong E4P_DATABASE_URL or E4P_DATA_DIR was a
    traceback from deep in the driver or pathlib."""
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError, DBAPIError, NoSuchModuleError

    from .db import quiet_alembic, upgrade

    quiet_alembic()
    from alembic.util import CommandError

    try:
        settings.ensure_dirs()
    except OSError as e:
        print(f"e4p: cannot use the data folder {settings.data_dir} (E4P_DATA_DIR): {e.strerror or e}"
              + (f": {e.filename}" if e.filename else ""), file=sys.stderr)
        raise typer.Exit(1) from None
    shown = settings.db_url  # as given where it does not parse, else without its password
    try:
        url = make_url(settings.db_url)
        shown = url.render_as_string(hide_password=True)
        if url.get_backend_name() not in ("sqlite", "postgresql"):
            raise ArgumentError(f"e4p runs on SQLite or PostgreSQL (postgresql+psycopg://user@host/db), "
                                f"not {url.get_backend_name()}")
        upgrade(settings)
    except (ArgumentError, DBAPIError, NoSuchModuleError) as e:
        reason = " ".join(str(getattr(e, "orig", None) or e).split("\n")[0].split())
        print(f"e4p: cannot use the database {shown} (E4P_DATABASE_URL): {reason}", file=sys.stderr)
        raise typer.Exit(1) from None
    except CommandError as e:  # a database a newer e4p upgraded, this one rolled back onto it: a traceback
        print(f"e4p: cannot use the database {shown} (E4P_DATABASE_URL): {e}; a newer e4p upgraded it past "
              "the migrations this one has: run that e4p, or restore the database's backup from before it",
              file=sys.stderr)
        raise typer.Exit(1) from None


def _hold_data_folder(settings, port: int):
    """One `e4p serve` to a data folder, held by a lock for its life (the kernel lets go of it
    however the server ends). A second one, on another port (`make run` while an earlier server
    still ran), emptied tmp/ as it started, under the first one's uploads and their validation."""
    import fcntl

    f = open(settings.data_dir / "serve.lock", "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        holder = f.read().strip() or "another e4p serve"
        print(f"e4p: {holder} serves the data folder {settings.data_dir} already: use that server (its workers "
              "are its own), or stop it first, or give this one another E4P_DATA_DIR", file=sys.stderr)
        raise typer.Exit(1) from None
    f.seek(0)
    f.truncate()
    f.write(f"e4p serve (pid {os.getpid()} on {socket.gethostname()}, port {port})\n")
    f.flush()
    return f


def _bootstrap(settings, port: int):
    """Set the data folder up for this server; returns the lock it holds it by."""
    from .auth import bootstrap_admin
    from .db import get_database
    from .storage import BlobStore

    _upgrade(settings)
    held = _hold_data_folder(settings, port)
    db = get_database(settings.db_url)
    try:
        with db.write() as s:
            key, replaced = bootstrap_admin(s, settings)
    except ValueError as e:  # E4P_ADMIN_KEY names a revoked key
        print(f"e4p: {e}", file=sys.stderr)
        raise typer.Exit(1) from None
    for kid in replaced:
        print(f"e4p: revoked key {kid}, the E4P_ADMIN_KEY set before this one", flush=True)
    if key:
        path = settings.data_dir / "admin.key"
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(key + "\n")
        print(f"e4p: created the admin API key (shown once, also saved to {path}, mode 0600):\n\n    {key}\n",
              flush=True)
    cleaned = BlobStore(settings).clean_tmp()
    if cleaned:
        print(f"e4p: removed {cleaned} leftover temporary file(s) of interrupted uploads", flush=True)
    return held


def _check_data_folder(settings, who: str) -> None:
    """Stop a process whose data folder does not hold the files its database lists: a worker on
    another host with a folder of its own failed every job it claimed, jobs that a worker reading
    the service's folder would have run (and a server there answered 500 for checkpoints)."""
    from sqlalchemy import select

    from .db import get_database
    from .models import Dataset
    from .storage import SHARED_DATA_FOLDER, BlobStore

    try:
        with get_database(settings.db_url).read() as s:
            newest = s.execute(select(Dataset.id, Dataset.sha256).order_by(Dataset.id.desc()).limit(5)).all()
    except Exception:  # the database away at start: a worker waits for it, and there is nothing to compare
        return
    store = BlobStore(settings)
    if newest and not any(store.path_for(sha).exists() for _, sha in newest):
        ids = ", ".join(str(i) for i, _ in newest)
        print(f"e4p: this {who}'s data folder {settings.data_dir} holds none of the files of the database's newest "
              f"datasets ({ids}). {SHARED_DATA_FOLDER}", file=sys.stderr)
        raise typer.Exit(1)


def _listen(host: str, port: int) -> socket.socket:
    """The API's listening socket, bound before anything starts (uvicorn would bind it only
    after the workers started and the dashboard's address was printed)."""
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)  # uvicorn's rule
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn does: restart past TIME_WAIT
    try:
        sock.bind((host, port))
    except OSError as e:
        sock.close()
        hint = (" (another e4p serve? stop it, or pick another port: e4p serve --port N, make run PORT=N)"
                if e.errno == errno.EADDRINUSE else "")
        print(f"e4p: cannot listen on {host}:{port}: {e.strerror or e}{hint}", file=sys.stderr)
        raise typer.Exit(1) from None
    return sock


WILDCARD_HOSTS = ("0.0.0.0", "::")  # every interface, IPv4 or IPv6


def _address(host: str, port: int) -> str:
    """The URL to open for a listening address: this machine's name for a wildcard address
    (a browser elsewhere cannot open 0.0.0.0), an IPv6 address in brackets."""
    if host in WILDCARD_HOSTS:
        host = socket.gethostname()
    return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"


class _StopOnSignal:
    """serve's SIGTERM/SIGINT handler: records the signal and asks uvicorn to stop, nothing more.

    It used to raise SystemExit, which lands wherever the main thread happens to be: inside a
    finaliser (a logging handler's weakref callback, in one CI run) Python prints "Exception
    ignored" and carries on, so a SIGTERM during startup was lost and serve ran on. uvicorn
    installs its own handlers while it serves and raises the signal again once it has shut
    down; this one sees that too, and serve exits 128 + signal after stopping its workers."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self.server = None  # the uvicorn.Server once it exists

    def __call__(self, signum: int, _frame) -> None:
        self.signum = signum
        if self.server is not None:
            self.server.should_exit = True  # an attribute store: safe at any point of the main thread


@cli.command()
def serve(host: str = "127.0.0.1", port: Annotated[int, typer.Option(min=1, max=65535)] = 8000,
          workers: Annotated[int, typer.Option(min=0, help="worker processes (0: API only)")] = 1) -> None:
    """Upgrade the database, start the API and worker processes; stop all on SIGINT/SIGTERM."""
    import logging

    import uvicorn

    from .main import create_app

    settings = get_settings()
    logging.basicConfig(level=settings.log_level, format="%(message)s")  # JSON lines from e4p's loggers
    sock = _listen(host, port)  # first: a port in use stops here, before the database or any worker is touched
    stop = _StopOnSignal()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, stop)
    held = _bootstrap(settings, port)  # the data folder, until this server has stopped
    _check_data_folder(settings, "server")
    procs = None
    if workers > 0 and stop.signum is None:
        from worker.processes import die_with_parent

        serve_pid = os.getpid()  # the workers stop with serve, even one killed by SIGKILL
        procs = subprocess.Popen([sys.executable, "-m", "worker", "--concurrency", str(workers)],
                                 preexec_fn=lambda: die_with_parent(serve_pid))
    try:
        base = _address(host, port)
        print(f"e4p: dashboard {base}/   API docs {base}/docs   data {settings.data_dir}   "
              f"database {settings.db_url.split('@')[-1]}   workers {workers}"
              + (f"   (listening on every interface, {host})" if host in WILDCARD_HOSTS else ""), flush=True)
        config = uvicorn.Config(create_app(settings), host=host, port=port, access_log=False,
                                log_level=settings.log_level.lower(), timeout_graceful_shutdown=10)
        stop.server = server = uvicorn.Server(config)
        if stop.signum is None:  # a signal before this point has nothing left to stop but the workers
            server.run(sockets=[sock])
    finally:
        if procs is not None and procs.poll() is None:
            procs.send_signal(signal.SIGTERM)
            try:
                procs.wait(timeout=40)
            except subprocess.TimeoutExpired:
                procs.kill()
        held.close()
    if stop.signum is not None:
        raise SystemExit(128 + stop.signum)


@cli.command()
def worker(concurrency: Annotated[int, typer.Option(min=1, help="job processes")] = 1,
           kinds: Annotated[Optional[str], typer.Option(
               help="comma-separated job kinds to take, e.g. train,evaluate on a GPU host (default: every kind)")
           ] = None) -> None:
    """Run job workers alone (any number, on any host sharing the database and data folder).

    Another host reaches them with the server's E4P_DATABASE_URL and E4P_DATA_DIR (a shared folder)."""
    from worker.registry import KINDS, load_plugins
    from worker.runner import run_workers

    settings = get_settings()
    taken = None
    if kinds is not None:
        load_plugins(settings.plugins)  # a plugin's kinds are kinds too
        taken = sorted({k.strip() for k in kinds.split(",") if k.strip()})
        unknown = [k for k in taken if k not in KINDS]
        if not taken or unknown:
            raise typer.BadParameter(f"{', '.join(map(repr, unknown)) or 'none given'}: the job kinds are "
                                     f"{', '.join(sorted(KINDS))}", param_hint="--kinds")
    _wait_for_setup(settings)
    _upgrade(settings)
    _check_data_folder(settings, "worker")
    run_workers(concurrency, taken)


def _wait_for_setup(settings, every: float = 1.0) -> None:
    """Wait for `e4p serve` (or `e4p upgrade`) to make the database, saying so once. A worker started
    from another folder than the server's made a database of its own under ./var and idled on it for
    good, silently; one started beside the server (docker compose starts both at once) may just be
    early."""
    where = _not_set_up(settings.db_url)
    if where is None:
        return
    print(f"e4p: no e4p database {where} yet; waiting for `e4p serve` or `e4p upgrade` to make it. A worker "
          f"runs the jobs of the server whose database it shares: give it that server's E4P_DATA_DIR (here "
          f"{settings.data_dir}) or E4P_DATABASE_URL", file=sys.stderr, flush=True)
    try:
        while _not_set_up(settings.db_url) is not None:
            time.sleep(every)
    except KeyboardInterrupt:
        raise typer.Exit(130) from None


@cli.command()
def upgrade() -> None:
    """Upgrade the database to the latest migration."""
    _upgrade(get_settings())
    print("e4p: database at the latest migration")


def _db():
    """The service's database, for `e4p keys`, never a new one: run from another folder than the
    server's, `e4p keys create` made a database of its own under ./var, and printed a key that no
    server knew (a 401 on every call of the station given it)."""
    from .db import get_database

    settings = get_settings()
    if (where := _not_set_up(settings.db_url)) is not None:
        print(f"e4p: no e4p database {where}: run e4p keys where e4p serve runs, with its E4P_DATA_DIR "
              f"(here {settings.data_dir}) or E4P_DATABASE_URL; `e4p serve` or `e4p upgrade` makes one",
              file=sys.stderr)
        raise typer.Exit(1)
    _upgrade(settings)
    return get_database(settings.db_url)


def _not_set_up(db_url: str) -> str | None:
    """Where the database would be, if `e4p serve` or `e4p upgrade` never made it there; None when it
    did, or when asking fails (`_upgrade` then names why the database cannot be used)."""
    from sqlalchemy import create_engine, inspect
    from sqlalchemy.engine import make_url

    try:
        url = make_url(db_url)
        if url.get_backend_name() == "sqlite":
            return None if url.database and Path(url.database).exists() else f"at {url.database}"
        engine = create_engine(url)
        try:
            with engine.connect() as conn:
                made = inspect(conn).has_table("alembic_version")
        finally:
            engine.dispose()
        return None if made else f"in {url.render_as_string(hide_password=True)}"
    except Exception:  # noqa: BLE001 - a bad URL or a refused connection: `_upgrade` says which
        return None


@keys_cli.command("create")
def keys_create(name: Annotated[str, typer.Option()],
                scopes: Annotated[str, typer.Option(help="comma-separated: read, upload, admin")] = "read,upload",
                projects: Annotated[Optional[str], typer.Option(help="comma-separated project names")] = None,
                as_json: JsonOpt = False) -> None:
    """Create a key (a station's: --scopes upload,read --projects atx); its secret is printed once."""
    from .auth import create_key

    with _db().write() as s:
        try:
            # --projects "$EMPTY" is a list emptied by mistake, refused by create_key, not a key on every project
            listed = None if projects is None else [p.strip() for p in projects.split(",") if p.strip()]
            key, row = create_key(s, name, [x.strip() for x in scopes.split(",")], listed)
        except ValueError as e:  # a misspelt scope or project: nothing created
            print(f"e4p: {e}", file=sys.stderr)
            raise typer.Exit(2) from None
        made = {"id": row.id, "name": row.name, "scopes": row.scopes, "projects": row.projects, "key": key}
    if as_json:
        print(json.dumps(made))
        return
    record(_key_row(made), ["id", "name", "scopes", "projects"], f"key {row.id}")
    print(f"key: {key}")
    print("e4p: shown once (the server keeps only its hash): give it to the station as E4P_API_KEY, or as api_key "
          "in ~/.config/e4p/config.json", file=sys.stderr)


@keys_cli.command("list")
def keys_list(as_json: JsonOpt = False) -> None:
    """Every key: id, name, prefix, scopes, projects, revoked (never the secret)."""
    from sqlalchemy import select

    from .models import ApiKey

    with _db().read() as s:
        rows = [{"id": k.id, "name": k.name, "prefix": k.prefix, "scopes": k.scopes, "projects": k.projects,
                 "revoked": k.revoked_at is not None} for k in s.scalars(select(ApiKey).order_by(ApiKey.id))]
    # a table, as every other listing prints one (these were JSON lines)
    _print(rows, as_json, lambda r: table([_key_row(k) for k in r], ["id", "name", "prefix", "scopes", "projects",
                                                                     "revoked"], "API keys"))


def _key_row(k: dict) -> dict:
    """A key as a person reads it: its scopes and projects as words, and a key on no list is on every project."""
    return {**k, "scopes": ",".join(k["scopes"]), "projects": ",".join(k["projects"]) if k["projects"] else "all"}


@keys_cli.command("revoke")
def keys_revoke(key_id: int) -> None:
    """Revoke a key by id: a 401 from then on (within 5 s, the servers' key cache)."""
    from .auth import revoke_key

    with _db().write() as s:
        ok = revoke_key(s, key_id)
    if not ok:
        print(f"e4p: no active key with id {key_id}", file=sys.stderr)
        raise typer.Exit(1)
    print(f"e4p: revoked key {key_id}")


# ---------------------------------------------------------------- a station's commands

UrlOpt = Annotated[Optional[str], typer.Option("--url", help="server address (else E4P_URL or the config file)")]
KeyOpt = Annotated[Optional[str], typer.Option("--key", help="API key (else E4P_API_KEY or the config file)")]


YesOpt = Annotated[bool, typer.Option("--yes", help="do not ask")]
# a listing's project, as every other station command takes it (`e4p jobs atx`), or as --project
ProjectArg = Annotated[Optional[str], typer.Argument(help="only this project's", show_default=False)]
ProjectOpt = Annotated[Optional[str], typer.Option("--project", help="the same as PROJECT", show_default=False)]


def _one_project(arg: str | None, opt: str | None) -> str | None:
    if arg is not None and opt is not None and arg != opt:
        print(f"e4p: two projects given ({arg!r} and --project {opt!r}); give one", file=sys.stderr)
        raise typer.Exit(2)
    return arg if arg is not None else opt


def _delete(url, key, yes: bool, fetch, question, delete, what: str) -> None:
    """The CLI's deletions: read what is to go (a misspelt id fails here, before the question),
    ask unless --yes (no terminal to answer: aborted, nothing deleted), delete, say so."""
    with _client(url, key) as c:
        thing = _run(lambda: fetch(c))
        if not yes:
            typer.confirm(question(thing), abort=True)
        _run(lambda: delete(c))
    print(f"e4p: deleted {what}" + (f" of project {thing['project']!r}" if "project" in thing else ""))


def _client(url: str | None, key: str | None):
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


def _run(fn):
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


def _print(obj, as_json: bool, show) -> None:
    if as_json:
        print(json.dumps(obj, indent=2))
    else:
        show(obj)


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
    with _client(url, key) as c:
        p = _run(lambda: c.create_project(name, **given))
    _print(p, as_json, lambda x: record(x, PROJECT_COLUMNS, "project"))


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
    with _client(url, key) as c:
        p = _run(lambda: c.update_project(name, **given))
    _print(p, as_json, lambda x: record(x, PROJECT_COLUMNS, "project"))


@projects_cli.command("list")
def projects_list(url: UrlOpt = None, key: KeyOpt = None, as_json: JsonOpt = False) -> None:
    """The projects this key may see."""
    with _client(url, key) as c:
        rows = _run(c.projects)
    _print(rows, as_json, lambda r: table(r, PROJECT_COLUMNS, "projects", empty="no projects this key may see: an "
                                          "admin key makes one with e4p projects create NAME"))


@projects_cli.command("delete")
def projects_delete(name: str, yes: YesOpt = False, url: UrlOpt = None, key: KeyOpt = None) -> None:
    """Delete a project with its datasets, jobs, boundaries and runs (admin key); cancel its jobs first."""
    _delete(url, key, yes, lambda c: {**c.project(name), "datasets": len(c.datasets(name))},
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
    with _client(url, key) as c:
        rows = _run(lambda: c.datasets(project, source))
    _print(rows, as_json, lambda r: table(r, DATASET_COLUMNS, f"{project}: datasets", empty=(
        f"no {source + ' ' if source else ''}datasets in {project} yet: e4p upload {project} FILE "
        f"--source {source or 'pt'}")))


@datasets_cli.command("show")
def datasets_show(dataset_id: int, url: UrlOpt = None, key: KeyOpt = None, as_json: JsonOpt = False) -> None:
    """One dataset: its episodes, features and per-dimension action statistics."""
    with _client(url, key) as c:
        d = _run(lambda: c.dataset(dataset_id))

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
    _print(d, as_json, show)


@datasets_cli.command("delete")
def datasets_delete(dataset_id: int, yes: YesOpt = False, url: UrlOpt = None, key: KeyOpt = None) -> None:
    """Delete a dataset (admin key); the boundaries computed from it turn stale (and are diagnosed again
    where the project auto-diagnoses)."""
    _delete(url, key, yes, lambda c: c.dataset(dataset_id),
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
    with _client(url, key) as c:
        for path in paths:
            try:
                ds = _run(lambda: c.upload(path, project, source, name, task_index=task_index, resumable=resumable))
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
        _print(done if len(paths) > 1 else done[0], True, show)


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
    project = _one_project(project, project_opt)
    with _client(url, key) as c:
        while True:
            rows = _run(lambda: c.jobs(project, status, kind))
            if watch and not as_json:
                print("\x1b[2J\x1b[H", end="")
            _print(rows, as_json, lambda r: table(r, JOB_COLUMNS, "jobs", empty="no jobs" + "".join(
                f" {w} {v}" for w, v in (("in", project), ("of kind", kind), ("with status", status)) if v)))
            queued = sum(j["status"] == "queued" for j in rows)
            if queued and not as_json and _run(c.healthz).get("workers") == 0:
                _say_no_worker(f"the {queued} queued job(s)")
            if not watch:
                return
            time.sleep(2)


@cli.command()
def job(job_id: int, url: UrlOpt = None, key: KeyOpt = None, as_json: JsonOpt = False) -> None:
    """One job, with its result."""
    with _client(url, key) as c:
        j = _run(lambda: c.job(job_id))
    _show_job(j, as_json, f"job {job_id}")


@cli.command()
def workers(url: UrlOpt = None, key: KeyOpt = None, as_json: JsonOpt = False) -> None:
    """The worker processes the server has seen, alive or when last seen (an admin key on every project)."""
    with _client(url, key) as c:
        rows = _run(c.workers)
    _print(rows, as_json, lambda r: table(r, ["id", "host", "pid", "alive", "kinds", "job_id", "started_at",
                                              "seen_at"], "workers"))
    if not as_json and not any(w["alive"] for w in rows):
        _say_no_worker("queued jobs")


@cli.command()
def cancel(job_id: int, url: UrlOpt = None, key: KeyOpt = None, as_json: JsonOpt = False) -> None:
    """Cancel a job: a queued one never starts, a running one stops within seconds."""
    with _client(url, key) as c:
        j = _run(lambda: c.cancel(job_id))
    _print(j, as_json, lambda x: record(x, JOB_COLUMNS, f"job {job_id}"))


def _param_opt(example: str):
    """The -p option, with an example of the command's own kind (evaluate's showed train's source_weights)."""
    return Annotated[Optional[list[str]], typer.Option(
        "--param", "-p", help=f"any other param of the job kind (docs/jobs.md), key=value, the value as JSON when "
                              f"it parses: {example}")]


DiagnoseParamOpt = _param_opt("-p seed=1 -p n_bootstrap=1000 (pm: -p steps=2000; tm: -p train_steps=4000)")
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
    _print(j, as_json, lambda x: _job_record(x, title))
    if not as_json:  # a diagnosis's warnings (a classifier that never beat chance, pm on another scale)
        for w in ((j.get("result") or {}).get("curve") or {}).get("warnings", []):
            print(f"warning: {w}")
        for source, why in ((j.get("params") or {}).get("left_out") or {}).items():
            print(f"note: {source} left out of the run: {why}")  # a run trained without it
        for why in ((j.get("params") or {}).get("stale") or {}).values():
            print(f"warning: {why}")


def _submit_and_maybe_wait(c, submit, wait: bool, as_json: bool, title: str) -> None:
    j = _run(submit)
    if wait:
        try:
            j = _run(lambda: c.wait(j))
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
    with _client(url, key) as c:
        kind = f"diagnose_{which}"
        _submit_and_maybe_wait(c, lambda: c.submit(project, kind, params), wait, as_json, kind)


@cli.command()
def boundaries(project: str, url: UrlOpt = None, key: KeyOpt = None, as_json: JsonOpt = False) -> None:
    """The current t_pm and t_tm with their intervals."""
    with _client(url, key) as c:
        b = _run(lambda: c.boundaries(project))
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
    _print(b, as_json, show)


def _latest_diagnosis(c, project: str, source: str) -> dict | None:
    """The project's newest diagnose_pm (diagnose_tm) job, if it has one."""
    latest = c.jobs(project, kind=f"diagnose_{source}", limit=1)
    return latest[0] if latest else None


def _missing_boundary(c, project: str, boundary: str) -> str:
    """Why a project has no t_pm (t_tm): its latest diagnosis is on its way, or failed and why, or never ran."""
    source = boundary.removeprefix("t_")
    last = _run(lambda: _latest_diagnosis(c, project, source))
    if last and last["status"] in ("queued", "running"):
        return f"diagnose_{source} job {last['id']} is {last['status']} (e4p job {last['id']})"
    if last and last["status"] == "failed":
        why = (last.get("error") or last.get("message") or "").strip().splitlines()
        return (f"diagnose_{source} job {last['id']} failed" + (f": {why[0]}" if why else "")
                + f" (e4p job {last['id']})")
    needs = "pt and pm datasets" if source == "pm" else "a pt dataset"
    return f"queue its diagnosis with `e4p diagnose {project} {source}` (it needs {needs})"


def _say_diagnoses_under_way(c, project: str) -> None:
    """After an upload: the diagnoses on their way (auto_diagnose queues them), which a station otherwise
    learnt of only by listing jobs. A key that may not read jobs (upload alone) is told nothing."""
    from e4p.client import E4PError

    try:
        pending = [j for j in (_latest_diagnosis(c, project, s) for s in ("pm", "tm"))
                   if j and j["status"] in ("queued", "running")]
    except E4PError:
        return
    if pending:
        print("e4p: on their way: " + ", ".join(f"{j['kind']} job {j['id']} ({j['status']})" for j in pending)
              + f"; e4p jobs {project} --watch follows them", file=sys.stderr)
    for j in pending:  # what a queued one's message says beyond that it is queued: no live worker takes it
        if j["status"] == "queued" and j["message"] not in ("queued", "queued by auto_diagnose"):
            print(f"e4p: {j['kind']} job {j['id']} is {j['message']}", file=sys.stderr)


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
    with _client(url, key) as c:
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
        params["dataset_ids"] = _ids(datasets, "--datasets")
    params.update(_params(param))  # n_chunks, steps, seed, or a whole simulator spec: there was no way to give them
    with _client(url, key) as c:
        _submit_and_maybe_wait(c, lambda: c.evaluate(project, run_id, **params), wait, as_json, "evaluate")


def _ids(text: str, option: str, example: str = "3,4") -> list[int]:
    """Comma-separated whole numbers (ids, counts), or exit 2 saying what the option takes."""
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        print(f"e4p: {option} takes comma-separated whole numbers, e.g. {example}; got {text!r}", file=sys.stderr)
        raise typer.Exit(2) from None


@runs_cli.command("list")
def runs_list(project: ProjectArg = None, project_opt: ProjectOpt = None, url: UrlOpt = None, key: KeyOpt = None,
              as_json: JsonOpt = False) -> None:
    """Training runs (and t_tm probes), newest first: windows, status, step; in a project, with their
    validation loss and latest evaluations (as `runs compare` gives them), to find the one to compare."""
    project = _one_project(project, project_opt)
    columns = ["id", "project", "purpose", "status", "admission", "windows", "step"]
    with _client(url, key) as c:
        rows = _run(lambda: c.runs(project))
        if project and rows and not as_json:
            compared = _run(lambda: c.compare(project, [x["id"] for x in rows]))["runs"]  # in the order asked
            # a probe's purpose beside its admission, the project as the title: room on 80 columns for the figures
            rows = [{**r, "admission": r["admission"] + (" (probe)" if r["purpose"] == "probe" else ""),
                     "final_val_loss": f["final_val_loss"], "action_mse": f["action_mse"],
                     "success": _success(f["evaluations"].get("simulator"))} for r, f in zip(rows, compared)]
            columns = ["id", "status", "admission", "windows", "step", "final_val_loss", "action_mse", "success"]
    _print(rows, as_json, lambda r: table(r, columns, project or "runs",
                                          empty=f"no runs in {project} yet: e4p train {project}" if project
                                          else "no runs yet"))


@runs_cli.command("checkpoint")
def runs_checkpoint(run_id: int, out: Annotated[Optional[str], typer.Option(
                        "--out", help="the file to write, or a folder for run-ID.safetensors (default: here)")] = None,
                    url: UrlOpt = None, key: KeyOpt = None) -> None:
    """Download a run's policy (safetensors), checked against the server's SHA-256."""
    dest = out or f"run-{run_id}.safetensors"  # a str: its trailing slash says a folder
    with _client(url, key) as c:
        path = _run(lambda: c.checkpoint(run_id, dest))
    print(f"e4p: run {run_id}'s policy written to {path} ({path.stat().st_size:,} bytes); "
          "load it with e4p.policy.FlowPolicy.load")


@runs_cli.command("delete")
def runs_delete(run_id: int, yes: YesOpt = False, url: UrlOpt = None, key: KeyOpt = None) -> None:
    """Delete a run, its loss curve, evaluations and checkpoint (admin key); refused while a job uses it."""
    _delete(url, key, yes, lambda c: c.run(run_id),
            lambda r: f"delete {r['admission']} {r['purpose']} run {run_id} ({r['status']}, step {r['step']}) "
                      f"of project {r['project']!r}, with its checkpoint?",
            lambda c: c.delete_run(run_id), f"run {run_id}")


def _success(ev: dict | None) -> str | None:
    """A closed-loop evaluation as `successes/episodes [95% interval]`."""
    if not ev:
        return None
    return f"{ev['successes']}/{ev['episodes']} [{ev['ci_low']:.3f}, {ev['ci_high']:.3f}]"


@runs_cli.command("compare")
def runs_compare(project: str, run_ids: list[int], url: UrlOpt = None, key: KeyOpt = None,
                 as_json: JsonOpt = False) -> None:
    """Runs side by side: windows, π, final losses, evaluation."""
    with _client(url, key) as c:
        compared = _run(lambda: c.compare(project, run_ids))
    # a closed-loop success rate with its 95% interval and episodes: "0" beside "0.005" claimed a difference
    # that 200 episodes cannot resolve, which the interval shows
    rows = [{**r, "success": _success(r["evaluations"].get("simulator"))} for r in compared["runs"]]
    _print(compared, as_json, lambda _: table(rows, ["run_id", "admission", "windows", "pi", "final_val_loss",
                                                     "action_mse", "success"], f"{project}: runs compared"))
    if not as_json:
        for w in compared.get("warnings", []):
            print(f"e4p: warning: {w}", file=sys.stderr)


@cli.command("admission")
def admission_cmd(project: str, format: Annotated[str, typer.Option("--format", help="json, lerobot or openpi")] = "json",
                  url: UrlOpt = None, key: KeyOpt = None) -> None:
    """The windows to train with, or a snippet for a LeRobot or openpi training config."""
    with _client(url, key) as c:
        out = _run(lambda: c.admission(project, format))
    print(json.dumps(out, indent=2) if format == "json" else out)


# ---------------------------------------------------------------- the simulator

@sim_cli.command("generate")
def sim_generate(out: Annotated[Path, typer.Argument(help="where to write: a folder, a .zip or a .parquet")],
                 source: Annotated[str, typer.Option(help="pt, pm or tm: which device records the demos")],
                 episodes: Annotated[int, typer.Option(min=1, help="successful demonstrations to write")],
                 task: Annotated[Optional[str], typer.Option(help="insert, coarse or plug (default: insert for "
                                                             "pt and pm, plug for tm)")] = None,
                 conditions: Annotated[Optional[str], typer.Option(help="full or narrow (default: narrow for pt, "
                                                                   "full for pm and tm)")] = None,
                 offset: Annotated[float, typer.Option(help="pm calibration offset, × the clearance")] = 2.0,
                 jitter: Annotated[float, typer.Option(help="pm per-frame jitter, × the clearance")] = 1.0,
                 latency: Annotated[float, typer.Option(help="pm latency, in clearances of travel")] = 1.0,
                 seed: int = 0,
                 format: Annotated[Optional[str], typer.Option(help="lerobot (v3.0 folder), lerobot-zip or parquet; "
                                                               "default from OUT's suffix")] = None) -> None:
    """Write simulated demonstrations as a LeRobot v3.0 dataset (or Parquet), ready for `e4p upload`."""
    from e4p.sim import PmKnobs, write_demonstrations

    fmt = format or {".parquet": "parquet", ".zip": "lerobot-zip"}.get(out.suffix, "lerobot")
    if fmt == "lerobot" and out.is_dir() and any(out.iterdir()):
        # written into, it mixed two datasets: a run of 30 episodes over one of 60 rewrote
        # meta/ and file-000 and left the first run's file-001 beside them
        print(f"e4p: {out} is a folder that holds files already: give a new (or empty) folder for the dataset",
              file=sys.stderr)
        raise typer.Exit(2)
    try:
        path = write_demonstrations(out, source=source, episodes=episodes, task=task, conditions=conditions,
                                    seed=seed, pm=PmKnobs(offset, jitter, latency), format=fmt)
    except ValueError as e:
        print(f"e4p: {e}", file=sys.stderr)
        raise typer.Exit(2)
    except OSError as e:  # a traceback said it of a folder that could not be made
        print(f"e4p: cannot write {out}: {e.strerror or e}", file=sys.stderr)
        raise typer.Exit(1)
    print(f"e4p: wrote {episodes} {source} episodes to {path}")


@cli.command()
def demo(project: str = "demo", steps: Annotated[int, typer.Option(help="training steps per run")] = 3000,
         eval_episodes: Annotated[int, typer.Option(help="closed-loop episodes per evaluation")] = 200,
         episodes: Annotated[str, typer.Option(help="pt,pm,tm demonstrations to generate (more pm places "
                                                    "t_pm better); other counts in the same --project add "
                                                    "datasets beside the first ones")] = "30,10,10",
         seed: int = 0, url: UrlOpt = None, key: KeyOpt = None, as_json: JsonOpt = False) -> None:
    """The tour: simulated pt/pm/tm data → both boundaries → native and ε4P runs → closed-loop success."""
    from .demo import DemoRefused, run_demo

    counts = _ids(episodes, "--episodes", "30,60,10")
    if len(counts) != 3 or min(counts) < 1:
        print(f"e4p: --episodes takes three counts of at least 1, pt,pm,tm (e.g. 30,60,10); got {episodes!r}",
              file=sys.stderr)
        raise typer.Exit(2)

    with _client(url, key) as c:
        say = (lambda s: print(s, file=sys.stderr)) if as_json else print
        try:
            res = _run(lambda: run_demo(c, project=project, steps=steps, eval_episodes=eval_episodes, seed=seed,
                                        say=say, episodes=tuple(counts)))
        except DemoRefused as e:
            print(f"e4p: {e}", file=sys.stderr)
            raise typer.Exit(1) from None
        except KeyboardInterrupt:  # it exited 130 saying nothing, its jobs going on
            print(f"\ne4p: stopped the demo; the jobs it queued go on (e4p jobs {project} lists them, e4p cancel ID "
                  f"stops one), and e4p demo again reuses its data and boundaries", file=sys.stderr)
            raise typer.Exit(130) from None
        base = c.base_url
    # as `runs compare` gives it: "0" beside "0.005", and "[0.0, 0.019]" beside "[0.001, 0.028]", read unevenly
    rows = [{"run": r["run_id"], "admission": r["admission"], "windows": r["windows"],
             "success": _success(r["evaluations"]["simulator"])} for r in res["compare"]["runs"]]
    res["dashboard"] = f"{base}/#project={project}"
    _print(res, as_json, lambda _: (table(rows, list(rows[0]), f"{project}: pt+pm+tm, native vs ε4P "
                                                               f"({eval_episodes} episodes each)"),
                                    print(res["verdict"]),
                                    print(f"done in {res['elapsed_s']:.0f} s; dashboard: {res['dashboard']}")))


def main(argv: list[str] | None = None) -> None:
    from pydantic import ValidationError

    from .settings import settings_problems

    try:
        cli(args=argv, prog_name="e4p")
    except ValidationError as e:  # an E4P_ variable it cannot use: a pydantic traceback said so before
        if e.title != "Settings":
            raise
        for line in settings_problems(e):
            print(f"e4p: {line}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
