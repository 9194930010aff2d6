"""The built-in job kinds and their params, checked in the API before anything is queued.

Each validator returns the params the handler will run with: defaults filled
in, dataset ids checked against the project and their sources, and for
`train` the admission windows resolved from the current boundaries, so a run
trains with exactly the windows (and boundary versions) it was queued with.
"""

from __future__ import annotations

import json

from sqlalchemy import select

from .registry import JobKind, ParamError, register

SOURCES = ("pt", "pm", "tm")
# diagnose_pm's folds and repeats by default, as e4p.separability's (which imports torch, as this
# module must not)
FOLDS = 5
REPEATS = 1


def _only(params: dict, allowed: set[str], kind: str) -> None:
    """Refuse params the kind does not read: a misspelt one (`pi` for `source_weights`)
    would otherwise queue a job that silently runs with the default instead."""
    unknown = set(params) - allowed
    if unknown:
        raise ParamError(f"{kind} has no param(s) {sorted(unknown)}; it takes {sorted(allowed)}")


def _int(params: dict, name: str, default: int, lo: int, hi: int, where: str = "params") -> int:
    v = params.get(name, default)
    if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
        raise ParamError(f"{where}.{name} must be an integer in [{lo}, {hi}], got {v!r}")
    return v


def _float(params: dict, name: str, default: float, lo: float, hi: float, *, open_lo=False, open_hi=False) -> float:
    from e4p.checks import within  # the library's own range check (and message), for a 422 here

    try:
        return within(f"params.{name}", params.get(name, default), lo, hi, open_lo=open_lo, open_hi=open_hi)
    except ValueError as e:
        raise ParamError(str(e)) from None


def source_dataset_ids(session, project, source: str) -> list[int]:
    """Every dataset id of `source` in the project, oldest first."""
    from app.models import Dataset

    return list(session.scalars(select(Dataset.id).where(Dataset.project_id == project.id, Dataset.source == source)
                                .order_by(Dataset.id)))


def _dataset_ids(session, project, source: str, ids, *, required: bool = True) -> list[int]:
    """Check ids (or take all of the project's datasets of `source` when None)."""
    from app.models import Dataset

    if ids is None:
        rows = source_dataset_ids(session, project, source)
        if required and not rows:
            raise ParamError(f"project {project.name!r} has no {source} dataset yet; upload one first")
        return rows
    if not isinstance(ids, list) or not all(isinstance(i, int) and not isinstance(i, bool) and 0 < i < 2**63
                                            for i in ids) or (required and not ids):
        raise ParamError(f"{source} dataset ids must be a non-empty list of integer ids, got {ids!r}")
    for i in ids:
        ds = session.get(Dataset, i)
        if ds is None or ds.project_id != project.id:
            raise ParamError(f"dataset {i} does not exist in project {project.name!r}")
        if ds.source != source:
            raise ParamError(f"dataset {i} ({ds.name!r}) is a {ds.source} dataset, not {source}")
    return list(ids)


def validate_describe(session, project, params: dict) -> dict:
    from app.models import Dataset

    _only(params, {"dataset_id"}, "describe")
    ds_id = params.get("dataset_id")
    if not isinstance(ds_id, int) or isinstance(ds_id, bool) or not 0 < ds_id < 2**63:
        raise ParamError("describe needs params.dataset_id, the integer id of one of the project's datasets")
    ds = session.get(Dataset, ds_id)
    if ds is None or ds.project_id != project.id:
        raise ParamError(f"dataset {ds_id} does not exist in project {project.name!r}")
    return {"dataset_id": ds_id}


def validate_diagnose_pm(session, project, params: dict) -> dict:
    # dataset ids left as None mean "all of the project's when the job starts", so a queued
    # auto-diagnosis covers data that arrives while it waits; the boundary records the ids used
    _only(params, {"pt_dataset_ids", "pm_dataset_ids", "n_flow_times", "sigma", "n_bootstrap", "steps", "seed",
                   "folds", "repeats", "auto"}, "diagnose_pm")
    pt = params.get("pt_dataset_ids")
    pm = params.get("pm_dataset_ids")
    _dataset_ids(session, project, "pt", pt)
    _dataset_ids(session, project, "pm", pm)
    return {"pt_dataset_ids": pt, "pm_dataset_ids": pm,
            "n_flow_times": _int(params, "n_flow_times", project.n_flow_times, 2, 256),
            # open at 0.5 as diagnose_pm and a project's σ are: |AUC − 0.5| ≤ 0.5 holds everywhere, and the
            # job was queued to fail in the worker ("sigma must be in (0, 0.5)")
            "sigma": _float(params, "sigma", project.sigma, 0, 0.5, open_lo=True, open_hi=True),
            "n_bootstrap": _int(params, "n_bootstrap", 200, 10, 5000),
            "steps": _int(params, "steps", 800, 50, 100_000),
            "folds": _int(params, "folds", FOLDS, 1, 20),
            "repeats": _int(params, "repeats", REPEATS, 1, 20),
            "seed": _int(params, "seed", 0, 0, 2**31 - 1), "auto": bool(params.get("auto", False))}


def _run_with_checkpoint(session, project, run_id):
    from app.models import Run

    if not isinstance(run_id, int) or isinstance(run_id, bool) or not 0 < run_id < 2**63:
        raise ParamError(f"params.run_id must be an integer run id, got {run_id!r}")
    run = session.get(Run, run_id)
    if run is None or run.project_id != project.id:
        raise ParamError(f"run {run_id} does not exist in project {project.name!r}")
    if run.checkpoint_sha256 is None:
        raise ParamError(run.no_checkpoint(), conflict=True)
    return run


def _pt_only(run) -> None:
    """t_tm is read from a policy trained on pt alone, over the whole flow-time axis (the paper's
    target policy). An ε4P or native run has learned tm's (and pm's) actions too, and its reliance
    differs: probing one made its t_tm the project's current boundary, which the next ε4P run took
    (0.128 read off the probe, 0.230 off the ε4P run trained with it)."""
    others = sorted(s for s, w in (run.pi or {}).items() if s != "pt" and w > 0)
    pt_window = [float(x) for x in (run.windows or {}).get("pt", [0.0, 1.0])]
    if others or pt_window != [0.0, 1.0]:
        what = (f"trained on {', '.join(['pt', *others])} (π {json.dumps(run.pi)})" if others
                else f"trained pt on the window {pt_window} only")
        raise ParamError(f"run {run.id} {what}: t_tm is read from a policy trained on pt alone over all of [0, 1]. "
                         "Probe a pt-only run (admission native, sources [\"pt\"]), or leave run_id out and "
                         "diagnose_tm trains one")


def _refuse_constant_context(session, project, pt_ids: list[int]) -> None:
    """Refuse a probe of pt whose context is the same in every frame, read off the datasets'
    statistics: d_ctx would be 0 at every t and t_tm 1 after minutes of training, with advice to
    train longer that could not help (e4p.reliance.require_varying_context, at the data itself).
    Refused here, auto_diagnose does not queue it either."""
    from app.models import Dataset
    from e4p.stats import NO_CONTEXT_TO_SWAP

    seen = set()
    for ds in session.scalars(select(Dataset).where(Dataset.id.in_(pt_ids))):
        stats = (ds.stats or {}).get("context_stats") or {}
        if stats.get("min") is None or stats["min"] != stats.get("max"):
            return  # varies (or is not known to be constant)
        seen.add(tuple(stats["min"]))
    if len(seen) == 1:
        (values,) = seen
        what = ("is empty: the project reads no context columns" if not values else
                f"is the same in every frame ({', '.join(f'{v:g}' for v in values)})")
        raise ParamError(f"t_tm cannot be read from the pt data of project {project.name!r}: its context {what}, "
                         + NO_CONTEXT_TO_SWAP)


def validate_diagnose_tm(session, project, params: dict) -> dict:
    _only(params, {"run_id", "pt_dataset_ids", "n_chunks", "n_partner_maps", "n_flow_times", "n_bootstrap",
                   "train_steps", "batch_size", "seed", "auto"}, "diagnose_tm")
    # before the run's checkpoint, which may be a 409 to ask again later: the numbers' 422 first
    plain = {"n_chunks": _int(params, "n_chunks", 256, 8, 100_000),
             "n_partner_maps": _int(params, "n_partner_maps", 5, 1, 100),
             "n_flow_times": _int(params, "n_flow_times", project.n_flow_times, 2, 256),
             "n_bootstrap": _int(params, "n_bootstrap", 200, 10, 5000),
             "train_steps": _int(params, "train_steps", 2000, 10, 1_000_000),
             "batch_size": _int(params, "batch_size", 256, 2, 65536),
             "seed": _int(params, "seed", 0, 0, 2**31 - 1), "auto": bool(params.get("auto", False))}
    run_id = params.get("run_id")
    if run_id is not None:
        _pt_only(_run_with_checkpoint(session, project, run_id))
    pt = params.get("pt_dataset_ids")
    _refuse_constant_context(session, project, _dataset_ids(session, project, "pt", pt))
    return {"run_id": run_id, "pt_dataset_ids": pt, **plain}


def _check_sources(sources) -> None:
    """params.sources: pt, pm and tm, each at most once, pt among them; the first thing wrong named."""
    if not isinstance(sources, list) or not sources:
        raise ParamError(f"params.sources must be a non-empty list of sources (pt, pm, tm), got {sources!r}")
    for i, s in enumerate(sources):
        if s not in SOURCES:
            raise ParamError(f"params.sources names {s!r}, which is not a source: pt, pm or tm")
        if s in sources[:i]:
            raise ParamError(f"params.sources names {s!r} twice; π is set by params.source_weights")
    if "pt" not in sources:
        raise ParamError(f"params.sources must include 'pt' (its data sets the normalisation and the validation "
                         f"loss), got {sources!r}")


def _weights(params: dict, name: str, sources: list[str]) -> dict | None:
    w = params.get(name)
    if w is None:
        return None
    if not isinstance(w, dict) or not all(k in sources and isinstance(v, (int, float)) and not isinstance(v, bool)
                                          and v >= 0 for k, v in w.items()):
        raise ParamError(f"params.{name} must map trained sources {sources} to non-negative numbers, got {w!r}")
    if name == "source_weights":  # every trained source named, not all zero: the trainer's own rule for π
        from e4p.windows import source_weights

        try:
            source_weights(dict.fromkeys(sources, 1), w)
        except ValueError as e:
            raise ParamError(f"params.source_weights: {e}") from None
    return {k: float(v) for k, v in w.items()}


def validate_train(session, project, params: dict) -> dict:
    from app.boundaries import current
    from e4p.windows import TIME_LAWS, AdmissionWindows

    _only(params, {"datasets", "sources", "admission", "source_weights", "loss_weights", "steps", "batch_size", "lr",
                   "seed", "nproc", "time_law", "val_fraction", "checkpoint_every", "log_every"}, "train")
    # first: `steps=-5` was answered "no t_pm yet: queue diagnose_pm", and refused only once it had run
    time_law = params.get("time_law", "uniform")
    if time_law not in TIME_LAWS:
        raise ParamError("params.time_law must be 'uniform' or 'beta'")
    plain = {"steps": _int(params, "steps", 2000, 1, 10_000_000),
             "batch_size": _int(params, "batch_size", 256, 2, 65536),
             "lr": _float(params, "lr", 1e-3, 0, 1, open_lo=True),
             "seed": _int(params, "seed", 0, 0, 2**31 - 1), "nproc": _int(params, "nproc", 1, 1, 64),
             "time_law": time_law, "val_fraction": _float(params, "val_fraction", 0.1, 0, 0.5),
             "checkpoint_every": _int(params, "checkpoint_every", 500, 1, 10_000_000),
             "log_every": _int(params, "log_every", 50, 1, 100_000)}
    datasets = params.get("datasets")
    admission = params.get("admission", "e4p")
    if datasets is None:
        explicit = "sources" in params
        sources = params["sources"] if explicit else list(SOURCES)
        if not explicit and isinstance(admission, dict) and all(s in SOURCES for s in admission) and "pt" in admission:
            # windows given for some sources train those: a window names what is admitted (they were
            # refused unless params.sources repeated them)
            sources, explicit = [s for s in SOURCES if s in admission], True
        _check_sources(sources)
        datasets = {s: _dataset_ids(session, project, s, None, required=(s == "pt")) for s in sources}
        if not explicit:  # the default: every source that has data
            datasets = {s: ids for s, ids in datasets.items() if ids}
    elif not isinstance(datasets, dict) or not set(datasets) <= set(SOURCES) or "pt" not in datasets:
        raise ParamError("params.datasets must map sources (pt required) to lists of dataset ids")
    else:
        datasets = {s: _dataset_ids(session, project, s, ids) for s, ids in datasets.items()}
    empty = [s for s, ids in datasets.items() if not ids]
    if empty:
        raise ParamError(f"project {project.name!r} has no {', '.join(empty)} dataset to train on")
    sources = list(datasets)
    bounds = current(session, project)
    used: dict[str, int] = {}
    left_out: dict[str, str] = {}  # source → why the run does without it

    def need(kind: str, source: str) -> float:
        b = bounds[kind]
        if b is None:
            raise ParamError(f"admission {admission!r} needs {kind} for the {source} data, but project "
                             f"{project.name!r} has no {kind} yet: queue diagnose_{source} (or upload {source} "
                             "data with auto_diagnose on) and wait for it", conflict=True)
        used[kind] = b.id
        return b.value

    try:
        if admission == "native":
            windows = AdmissionWindows.native(sources)
        elif admission in ("e4p", "opposite"):
            t_pm = need("t_pm", "pm") if "pm" in sources else None
            t_tm = need("t_tm", "tm") if "tm" in sources else None
            # at an end of the axis a boundary admits its source nowhere (t_pm = 1: pm is told from
            # pt at every flow time): a run of the project's data leaves that source out and says so;
            # one that names the source (sources, datasets, weights) is refused
            span = {"pm": (t_pm, 1.0) if admission == "e4p" else (0.0, t_pm),
                    "tm": (0.0, t_tm) if admission == "e4p" else (t_tm, 1.0)}
            for source in [s for s in sources if s in span and not span[s][1] > span[s][0]]:
                b = bounds["t_" + source]
                why = f"t_{source} = {b.value:g} (boundary {b.id}) admits {source} nowhere under {admission} admission"
                named = "sources" in params or "datasets" in params or any(
                    isinstance(params.get(w), dict) and source in params[w] for w in ("source_weights", "loss_weights"))
                if named:
                    raise ParamError(f"{why}: train without it (leave params.sources out, or give sources "
                                     f"without {source!r})")
                left_out[source] = why
                del datasets[source]
            sources = list(datasets)
            make = AdmissionWindows.e4p if admission == "e4p" else AdmissionWindows.opposite
            windows = make(t_pm, t_tm, sources)
        elif isinstance(admission, dict):
            unknown = [s for s in admission if s not in SOURCES]
            if unknown:
                raise ParamError(f"admission windows name {unknown[0]!r}, which is not a source: pt, pm or tm")
            if set(admission) != set(sources):
                raise ParamError(f"explicit admission windows must be given for exactly the trained sources "
                                 f"{sources}, got {sorted(admission)} (leave params.sources and params.datasets "
                                 "out to train the sources the windows name)")
            windows = AdmissionWindows(admission)
        else:
            raise ParamError("params.admission must be 'e4p', 'native', 'opposite' or {source: [lo, hi]}")
    except ValueError as e:
        if isinstance(e, ParamError):
            raise
        raise ParamError(f"admission windows: {e}") from None
    from app.boundaries import stale_reasons

    stale = stale_reasons(session, project, {k: bounds[k] for k in used},
                          "queue the run once that has run to train with the new one")
    return {"datasets": datasets, "admission": admission if isinstance(admission, str) else "explicit",
            "windows": windows.to_dict(), "boundary_ids": used, **({"left_out": left_out} if left_out else {}),
            **({"stale": stale} if stale else {}),
            "source_weights": _weights(params, "source_weights", sources),
            "loss_weights": _weights(params, "loss_weights", sources), **plain}


def _simulator(params: dict) -> dict:
    """The `simulator` option of `evaluate`: closed-loop success on an e4p.sim task."""
    from e4p.sim import TASKS

    sim = params["simulator"]
    if isinstance(sim, str):
        sim = {"task": sim}
    if not isinstance(sim, dict) or sim.get("task") not in TASKS:
        raise ParamError(f"params.simulator must be a task name or {{'task': ...}} with task one of {sorted(TASKS)}, "
                         f"got {params['simulator']!r}")
    unknown = set(sim) - {"task", "episodes", "execute", "seed", "conditions", "steps"}
    if unknown:
        raise ParamError(f"params.simulator has unknown field(s) {sorted(unknown)}")
    conditions = sim.get("conditions", "full")
    if conditions not in ("full", "narrow"):
        raise ParamError("params.simulator.conditions must be 'full' (the whole task) or 'narrow' (the teleop range)")
    # named where they are: "params.episodes" sent a user to a param evaluate does not take
    where = "params.simulator"
    return {"task": sim["task"], "conditions": conditions, "episodes": _int(sim, "episodes", 200, 1, 100_000, where),
            "execute": _int(sim, "execute", 8, 1, 1000, where), "steps": _int(sim, "steps", 10, 1, 1000, where),
            "seed": _int(sim, "seed", 0, 0, 2**31 - 1, where)}


def validate_evaluate(session, project, params: dict) -> dict:
    sim = params.get("simulator") is not None
    # with a simulator, its episodes, steps and seed go inside params.simulator
    _only(params, {"run_id", "simulator"} if sim else {"run_id", "simulator", "dataset_ids", "n_chunks", "steps", "seed"},
          "evaluate with a simulator" if sim else "evaluate")
    # before the run's checkpoint, which may be a 409 to ask again later: the params' 422 first
    plain = ({"simulator": _simulator(params)} if sim else
             {"n_chunks": _int(params, "n_chunks", 1024, 1, 1_000_000),
              "steps": _int(params, "steps", 10, 1, 1000), "seed": _int(params, "seed", 0, 0, 2**31 - 1)})
    run = _run_with_checkpoint(session, project, params.get("run_id"))
    if sim:
        _acts_in_simulator(session, run)
        return {"run_id": run.id, **plain}
    held_out = params.get("dataset_ids") is None
    ids = _held_out_of(session, run) if held_out else _dataset_ids(session, project, "pt", params["dataset_ids"])
    # named pt datasets the run trained on score its fit to its own episodes: said in the result and in
    # `runs compare`, where such an action error stood beside another run's on unseen episodes
    trained_on = [] if held_out else run.trained_on(ids)
    return {"run_id": run.id, "dataset_ids": ids, "held_out": held_out, "trained_on": trained_on, **plain}


def _acts_in_simulator(session, run) -> None:
    """Refuse a closed-loop evaluation of a policy that cannot act in the simulator, read off the
    layout of the datasets it trained on (every dataset of a project shares one), before a worker
    loads its checkpoint to find out. Its datasets all deleted, the job checks the policy itself."""
    from app.models import Dataset
    from e4p.sim import policy_mismatch

    ids = [i for of_source in (run.dataset_ids or {}).values() for i in of_source]
    ds = session.scalars(select(Dataset).where(Dataset.id.in_(ids)).limit(1)).first() if ids else None
    stats = ds.stats if ds is not None and ds.stats else {}
    dims = stats.get("action_dim"), stats.get("context_dim")
    if None not in dims and (why := policy_mismatch(*dims)):
        raise ParamError(f"run {run.id}'s policy {why}")


def _held_out_of(session, run) -> list[int]:
    """The pt datasets whose held-out episodes `evaluate` scores by default: the run's own,
    split again as its training split them (worker.training.split_validation)."""
    from app.models import Dataset

    ids = list(run.dataset_ids.get("pt") or [])
    if not run.config.get("val_fraction"):
        raise ParamError(f"run {run.id} held out no pt episodes (val_fraction 0): name held-out pt datasets "
                         "in params.dataset_ids")
    gone = [i for i in ids if session.get(Dataset, i) is None]
    if gone:
        raise ParamError(f"run {run.id}'s pt dataset(s) {gone} were deleted, so its held-out episodes cannot be "
                         "rebuilt: name pt datasets in params.dataset_ids")
    return ids


register(JobKind("describe", "worker.handlers.describe:run", validate_describe))
register(JobKind("diagnose_pm", "worker.handlers.diagnose_pm:run", validate_diagnose_pm))
register(JobKind("diagnose_tm", "worker.handlers.diagnose_tm:run", validate_diagnose_tm))
register(JobKind("train", "worker.handlers.train:run", validate_train))
register(JobKind("evaluate", "worker.handlers.evaluate:run", validate_evaluate))
