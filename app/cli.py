"""The `e4p` command: serve, worker, keys, upgrade."""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys

from .settings import get_settings


def _bootstrap(settings) -> None:
    from .auth import bootstrap_admin
    from .db import get_database, upgrade
    from .storage import BlobStore

    upgrade(settings)
    db = get_database(settings.db_url)
    with db.write() as s:
        key = bootstrap_admin(s, settings)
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


def cmd_serve(args) -> None:
    import uvicorn

    from .main import create_app

    settings = get_settings()
    import logging

    logging.basicConfig(level=settings.log_level, format="%(message)s")  # JSON lines from e4p's loggers
    _bootstrap(settings)
    workers = None
    if args.workers > 0:
        workers = subprocess.Popen([sys.executable, "-m", "worker", "--concurrency", str(args.workers)])
    base = f"http://{args.host}:{args.port}"
    print(f"e4p: dashboard {base}/   API docs {base}/docs   data {settings.data_dir}   "
          f"database {settings.db_url.split('@')[-1]}   workers {args.workers}", flush=True)
    try:
        uvicorn.run(create_app(settings), host=args.host, port=args.port, access_log=False,
                    log_level=settings.log_level.lower(), timeout_graceful_shutdown=10)
    finally:
        if workers is not None and workers.poll() is None:
            workers.send_signal(signal.SIGTERM)
            try:
                workers.wait(timeout=40)
            except subprocess.TimeoutExpired:
                workers.kill()


def cmd_worker(args) -> None:
    from worker.runner import run_workers

    settings = get_settings()
    from .db import upgrade

    upgrade(settings)
    run_workers(args.concurrency)


def cmd_upgrade(args) -> None:
    from .db import upgrade

    upgrade(get_settings())
    print("e4p: database at the latest migration")


def cmd_keys(args) -> None:
    from sqlalchemy import select

    from .auth import create_key, revoke_key
    from .db import get_database, upgrade
    from .models import ApiKey

    settings = get_settings()
    upgrade(settings)
    db = get_database(settings.db_url)
    if args.keys_cmd == "create":
        projects = [p for p in args.projects.split(",") if p] if args.projects else None
        with db.write() as s:
            key, row = create_key(s, args.name, args.scopes.split(","), projects)
        print(json.dumps({"id": row.id, "name": row.name, "scopes": row.scopes, "projects": row.projects,
                          "key": key}))
    elif args.keys_cmd == "list":
        with db.read() as s:
            for k in s.scalars(select(ApiKey).order_by(ApiKey.id)):
                print(json.dumps({"id": k.id, "name": k.name, "prefix": k.prefix, "scopes": k.scopes,
                                  "projects": k.projects, "revoked": k.revoked_at is not None}))
    elif args.keys_cmd == "revoke":
        with db.write() as s:
            ok = revoke_key(s, args.id)
        if not ok:
            sys.exit(f"e4p: no active key with id {args.id}")
        print(f"e4p: revoked key {args.id}")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="e4p", description="ε4P as a service")
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("serve", help="upgrade the database, start the API and worker processes")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8000)
    s.add_argument("--workers", type=int, default=1, help="worker processes (0: API only)")
    s.set_defaults(fn=cmd_serve)
    w = sub.add_parser("worker", help="run job workers alone")
    w.add_argument("--concurrency", type=int, default=1)
    w.set_defaults(fn=cmd_worker)
    u = sub.add_parser("upgrade", help="upgrade the database to the latest migration")
    u.set_defaults(fn=cmd_upgrade)
    k = sub.add_parser("keys", help="manage API keys")
    ks = k.add_subparsers(dest="keys_cmd", required=True)
    kc = ks.add_parser("create")
    kc.add_argument("--name", required=True)
    kc.add_argument("--scopes", default="read,upload", help="comma-separated: read, upload, admin")
    kc.add_argument("--projects", default=None, help="comma-separated project names (default: all)")
    ks.add_parser("list")
    kr = ks.add_parser("revoke")
    kr.add_argument("id", type=int)
    k.set_defaults(fn=cmd_keys)
    args = p.parse_args(argv)
    args.fn(args)


if __name__ == "__main__":
    main()
