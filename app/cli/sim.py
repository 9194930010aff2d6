"""The simulated precision benchmark: `sim generate` and the tour, `demo`."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from ..terminal import success, table
from .common import JsonOpt, KeyOpt, UrlOpt, call, cli, connect, emit, parse_ids, sim_cli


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
    from ..demo import DemoRefused, run_demo

    counts = parse_ids(episodes, "--episodes", "30,60,10")
    if len(counts) != 3 or min(counts) < 1:
        print(f"e4p: --episodes takes three counts of at least 1, pt,pm,tm (e.g. 30,60,10); got {episodes!r}",
              file=sys.stderr)
        raise typer.Exit(2)

    with connect(url, key) as c:
        say = (lambda s: print(s, file=sys.stderr)) if as_json else print
        try:
            res = call(lambda: run_demo(c, project=project, steps=steps, eval_episodes=eval_episodes, seed=seed,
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
             "success": success(r["evaluations"]["simulator"])} for r in res["compare"]["runs"]]
    res["dashboard"] = f"{base}/#project={project}"
    emit(res, as_json, lambda _: (table(rows, list(rows[0]), f"{project}: pt+pm+tm, native vs ε4P "
                                                             f"({eval_episodes} episodes each)"),
                                  print(res["verdict"]),
                                  print(f"done in {res['elapsed_s']:.0f} s; dashboard: {res['dashboard']}")))
