"""Running the service: `serve`, `worker`, `upgrade` and `keys`, which act on the database
directly (run them on the server machine)."""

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
from typing import Annotated, Optional

import typer

from ..settings import get_settings
from ..terminal import record, table
from .common import JsonOpt, cli, emit, keys_cli


def _upgrade(settings) -> None:
    """Upgrade the database to the latest migration, or exit 1 naming the data folder or the
    database and why it cannot be used: a wrong E4P_DATABASE_URL or E4P_DATA_DIR was a
    traceback from deep in the driver or pathlib."""
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError, DBAPIError, NoSuchModuleError

    from ..db import quiet_alembic, upgrade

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
    from ..auth import bootstrap_admin
    from ..db import get_database
    from ..storage import BlobStore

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

    from ..db import get_database
    from ..models import Dataset
    from ..storage import SHARED_DATA_FOLDER, BlobStore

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

    from ..main import create_app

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
    from ..db import get_database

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
    from ..auth import create_key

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

    from ..models import ApiKey

    with _db().read() as s:
        rows = [{"id": k.id, "name": k.name, "prefix": k.prefix, "scopes": k.scopes, "projects": k.projects,
                 "revoked": k.revoked_at is not None} for k in s.scalars(select(ApiKey).order_by(ApiKey.id))]
    # a table, as every other listing prints one (these were JSON lines)
    emit(rows, as_json, lambda r: table([_key_row(k) for k in r], ["id", "name", "prefix", "scopes", "projects",
                                                                   "revoked"], "API keys"))


def _key_row(k: dict) -> dict:
    """A key as a person reads it: its scopes and projects as words, and a key on no list is on every project."""
    return {**k, "scopes": ",".join(k["scopes"]), "projects": ",".join(k["projects"]) if k["projects"] else "all"}


@keys_cli.command("revoke")
def keys_revoke(key_id: int) -> None:
    """Revoke a key by id: a 401 from then on (within 5 s, the servers' key cache)."""
    from ..auth import revoke_key

    with _db().write() as s:
        ok = revoke_key(s, key_id)
    if not ok:
        print(f"e4p: no active key with id {key_id}", file=sys.stderr)
        raise typer.Exit(1)
    print(f"e4p: revoked key {key_id}")
