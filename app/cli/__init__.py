"""The `e4p` command.

Running the service: `serve`, `worker`, `upgrade`, `keys` (these act on the
database directly). A station's commands, over HTTP through `e4p.client`:
`projects`, `datasets`, `upload`, `jobs`, `job`, `cancel`, `diagnose`, `boundaries`,
`train`, `evaluate`, `runs`, `admission`. The server address and key come from --url/--key, else E4P_URL /
E4P_API_KEY, else the config file (E4P_CONFIG, default ~/.config/e4p/config.json,
`{"url": ..., "api_key": ...}`). Tables in a terminal; `--json` for scripts.
"""

from __future__ import annotations

import importlib
import sys

from .common import cli

# each registers its commands on `cli` as it is imported, and `e4p --help` lists them in that order
for _module in ("service", "data", "jobs", "runs", "sim"):
    importlib.import_module(f"{__name__}.{_module}")


def main(argv: list[str] | None = None) -> None:
    from pydantic import ValidationError

    from ..settings import settings_problems

    try:
        cli(args=argv, prog_name="e4p")
    except ValidationError as e:  # an E4P_ variable it cannot use: a pydantic traceback said so before
        if e.title != "Settings":
            raise
        for line in settings_problems(e):
            print(f"e4p: {line}", file=sys.stderr)
        sys.exit(2)

