"""A received file becomes a dataset: validate with e4p's readers, then store.

Shared by the one-shot upload and the tus upload, so both go through exactly
the same validation. Runs in a worker thread: it reads the whole file once,
while the file is flushed to disk and its SHA-256 finishes beside it. What the
digest decides (a corrupt transfer, the same bytes already stored) stops that
read as soon as the digest is known.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError

from e4p.data import DatasetError, Keys, Stopped, scan
from e4p.data.rate import same_rate

from .db import Database
from .episodes import check_new_episodes, lock_name, record_prints
from .models import Dataset, Project, Run
from .settings import Settings
from .storage import BlobStore, Hashing


@dataclass
class Ingested:
    dataset: Dataset
    created: bool


class OtherSource(DatasetError):
    """These bytes are already a dataset of another source of the project: a 409."""

    status = 409


class DigestMismatch(DatasetError):
    """The body is not the bytes its Content-Digest names: a 400, and nothing kept."""

    status = 400


class ProjectGone(DatasetError):
    """The project was deleted while the upload was validated: a 404, and nothing kept."""

    status = 404


def check_one_source(s, project: Project, source: str, sha256: str, label: str) -> None:
    """One recording is one source: the same file as pt and pm would be indistinguishable (t_pm
    reads 0, pm admitted everywhere), and as pt and tm both the target task and another. It is a
    station's wrong --source, so say which dataset holds it. `s` is a session."""
    other = s.scalars(select(Dataset).where(Dataset.project_id == project.id, Dataset.sha256 == sha256,
                                            Dataset.source != source)).first()
    if other is not None:
        raise OtherSource(f"these bytes are already {other.source} dataset {other.id} ({other.name!r}) of project "
                          f"{project.name!r}; one recording cannot also be {source}. If it was labelled wrongly, "
                          f"delete dataset {other.id} and upload it again as {source}", file=label)


def find_existing(db: Database, project_id: int, source: str, sha256: str) -> Dataset | None:
    with db.read() as s:
        return s.scalars(select(Dataset).where(Dataset.project_id == project_id, Dataset.source == source,
                                               Dataset.sha256 == sha256)).first()


def check_layout(db: Database, project: Project, desc, label: str) -> None:
    """Every dataset of a project must share one action and context layout: the
    sources are trained and diagnosed together, chunk against chunk."""
    with db.read() as s:
        other = s.scalars(select(Dataset).where(Dataset.project_id == project.id).order_by(Dataset.id).limit(1)).first()
    if other is None:
        return
    have = (other.stats.get("action_dim"), other.stats.get("context_dim"), bool(other.stats.get("has_task_index")))
    got = (desc.action_dim, desc.context_dim, bool(desc.has_task_index))
    if have == got:
        return
    # say what differs: a 4-D action beside 3-D ones was told to give task_index, which fixes nothing
    fixes = []
    if got[0] != have[0]:
        fixes.append(f"its action ({project.action_key!r}) must hold their {_values(have[0])} per frame: one "
                     "robot's action space, in one order")
    if got[1] - got[2] != have[1] - have[2]:  # task_index, where there is one, is the context's last value
        fixes.append(f"its context ({', '.join(map(repr, project.context_keys)) or 'no columns'}) must hold "
                     f"their {_values(have[1] - have[2])} besides task_index: check the project's context_keys")
    if have[2] and not got[2]:
        fixes.append("upload it with task_index=N, the task its demos show (the query parameter, tus metadata "
                     "'task_index', or e4p upload --task-index)")
    elif got[2] and not have[2]:
        fixes.append("drop its task_index column, which the project's datasets lack")
    raise DatasetError(f"this dataset has {_layout(*got)} but the datasets of project {project.name!r} have "
                       f"{_layout(*have)}; every source of a project must share one layout: {'; '.join(fixes)}",
                       file=label)


def _values(n: int, what: str = "") -> str:
    return f"{n} {what}value{'' if n == 1 else 's'}"


def _layout(action_dim: int, context_dim: int, has_task: bool) -> str:
    return (f"{_values(action_dim, 'action ')} and {_values(context_dim, 'context ')} per frame "
            f"({'with' if has_task else 'without'} task_index)")


def task_set(stats: dict) -> set[int] | None:
    """The tasks a dataset shows ({} without task_index); None where not known: more than its
    description lists, or a row described before descriptions listed their tasks that shows
    several (its context's last value spans more than one)."""
    if not stats.get("has_task_index"):
        return set()
    if "tasks" in stats:
        tasks = {t["task_index"] for t in stats["tasks"]}
        return tasks if len(tasks) == stats.get("n_tasks", len(tasks)) else None  # not all of them listed
    lo, hi = stats["context_stats"]["min"][-1], stats["context_stats"]["max"][-1]
    return {int(lo)} if lo == hi else None


def one_task(stats: dict) -> int | None:
    """The task a dataset shows, when it shows exactly one."""
    tasks = task_set(stats)
    return next(iter(tasks)) if tasks is not None and len(tasks) == 1 else None


def project_datasets(db: Database, project: Project) -> list:
    """(id, source, stats) of every dataset of the project: what the task checks read."""
    with db.read() as s:
        return s.execute(select(Dataset.id, Dataset.source, Dataset.stats)
                         .where(Dataset.project_id == project.id)).all()


def default_task(datasets: list, source: str) -> int | None:
    """The task of a pt or pm file without a task_index column: the one task the
    project's pt datasets show, if they show exactly one. pm is the target task by
    definition, shown by another device (a UMI zarr has no task column): giving it any
    other index would have the policy take pm for the demos of another task."""
    if source == "tm":
        return None
    tasks = {one_task(st) for _, src, st in datasets if src == "pt"}
    return tasks.pop() if len(tasks) == 1 else None  # None: no pt yet, or pt without one task


def _named(tasks: set[int]) -> str:
    return f"task_index {min(tasks)}" if len(tasks) == 1 else f"task_index {sorted(tasks)}"


def check_tasks(datasets: list, source: str, desc, label: str) -> None:
    """pm must show pt's tasks, tm others. LeRobot numbers each dataset's tasks from 0, so a
    tm dataset arrives as task 0 beside pt's task 0, and the policy could not tell the other
    task's demos from the target's. Checked on the tasks each dataset is known to show."""
    mine = task_set(desc.to_dict())
    if not mine:
        return
    known = [(i, src, t) for i, src, st in datasets if (t := task_set(st))]
    free = 1 + max([*mine] + [max(t) for _, _, t in known])
    how = "(the query parameter, tus metadata 'task_index', or e4p upload --task-index)"
    for i, src, tasks in known:
        if {src, source} != {"pt", "tm"} or not mine & tasks:
            continue
        both = mine & tasks
        shown = (f"this {source} dataset shows {_named(both)}, the task{'s' if len(both) > 1 else ''} of the "
                 f"project's {src} dataset {i}")
        if source == "pt":
            raise DatasetError(f"{shown}: the policy could not tell the target task's demos from the other task's. "
                               f"Delete that tm dataset and upload it again with task_index={free} {how}",
                               file=label, column="task_index")
        its = "it" if len(mine) == 1 else "its tasks from there"
        raise DatasetError(f"{shown}: the policy could not tell the other task's demos from the target's. "
                           f"Upload it with task_index={free} {how} to renumber {its}", file=label,
                           column="task_index")
    pt_tasks = set().union(*[t for _, src, t in known if src == "pt"])
    if source == "pm" and pt_tasks and not mine <= pt_tasks:
        # renumbered from pt's lowest task, do its tasks land on pt's?
        want = min(pt_tasks)
        fits = {t - min(mine) + want for t in mine} <= pt_tasks
        fix = "Renumber its task_index column to pt's tasks"
        if fits:
            fix = f"Upload it with task_index={want} {how}" + (" to renumber its tasks from there" if len(mine) > 1
                                                                else "")
        raise DatasetError(f"this pm dataset shows {_named(mine)} but the project's pt data shows "
                           f"{sorted(pt_tasks)}: pm is the target task recorded by another device, so it must show "
                           f"pt's task. {fix}", file=label, column="task_index")


def check_rate(datasets: list, desc, horizon: int, label: str) -> None:
    """Every dataset of a project at one frame rate, where both rates are known: an action chunk is
    `horizon` frames, so at another rate it is another span of the motion (e4p.data.rate)."""
    if desc.fps is None:
        return
    for i, src, st in datasets:
        fps = st.get("fps")
        if fps is not None and not same_rate(fps, desc.fps):
            step = round(desc.fps / fps)
            how = (f" (every {step}{'nd' if step == 2 else 'rd' if step == 3 else 'th'} frame of each episode)"
                   if step >= 2 and same_rate(desc.fps / step, fps) else "")
            raise DatasetError(f"this dataset is recorded at {desc.fps:g} fps but the project's {src} dataset {i} "
                               f"at {fps:g} fps: a chunk of {horizon} frames would span {horizon / desc.fps:.2f} s "
                               f"of motion here and {horizon / fps:.2f} s there, so the sources would differ by "
                               f"speed alone. Resample it to {fps:g} fps{how} before uploading", file=label)


def blob_lock(sha256: str) -> str:
    return f"blob:{sha256}"


def release_blob(db: Database, settings: Settings, sha256: str) -> None:
    """Remove a blob that no dataset or run checkpoint holds any more. In a transaction of its own,
    under the lock an upload of the same bytes takes (see `ingest`): it never deletes a blob that a
    row being written will point at."""
    with db.write() as s:
        db.lock(s, blob_lock(sha256))
        held = s.scalar(select(func.count()).select_from(Dataset).where(Dataset.sha256 == sha256))
        held += s.scalar(select(func.count()).select_from(Run).where(Run.checkpoint_sha256 == sha256))
        if not held:
            BlobStore(settings).delete(sha256)


def _same_task(ds: Dataset, task_index: int | None) -> Dataset:
    if task_index is not None and ds.task_index != task_index:
        given = (f"task_index {ds.task_index}" if ds.task_index is not None else
                 "its file's own task_index column" if ds.stats.get("has_task_index") else "no task_index")
        raise DatasetError(f"these bytes are already {ds.source} dataset {ds.id} of this project, with {given}; "
                           f"to give them task_index {task_index} instead, delete dataset {ds.id} first",
                           file=ds.name, column="task_index")
    return ds


class _Digest:
    """What an upload's SHA-256 decides, asked for while the validating read runs: a
    Content-Digest it contradicts (raises DigestMismatch), a dataset these bytes
    already are, or bytes that are already another source's (raises OtherSource)."""

    def __init__(self, db: Database, project: Project, source: str, hashing: Hashing, expected: str | None,
                 label: str):
        self.db, self.project, self.source, self.hashing = db, project, source, hashing
        self.expected, self.label = expected, label
        self.sha256: str | None = None
        self.existing: Dataset | None = None

    def decided(self) -> bool:
        """Whether the digest is known and leaves the validating read nothing to do (the
        `stop` of `scan`); False while it is still being computed."""
        return self.hashing.done() and self.settle()

    def settle(self) -> bool:
        """Wait for the digest and check it (once); True when it answers the upload by itself."""
        if self.sha256 is None:
            sha = self.hashing.result()
            if self.expected is not None and self.expected != sha:
                raise DigestMismatch(f"Content-Digest says sha-256 {self.expected} but the body hashes to {sha}; "
                                     "the upload was corrupted in transit and nothing was kept")
            self.existing = find_existing(self.db, self.project.id, self.source, sha)
            if self.existing is None:
                with self.db.read() as s:  # before the validating read ends; again under the blob's lock
                    check_one_source(s, self.project, self.source, sha, self.label)
            self.sha256 = sha
        return self.existing is not None


def ingest(db: Database, settings: Settings, project: Project, source: str, name: str | None, temp: Path,
           digest: Hashing, size: int, key_id: int | None, *, expected_sha256: str | None = None,
           on_created: Callable | None = None, label: str | None = None,
           task_index: int | None = None) -> Ingested:
    """Validate `temp` and record it as a dataset of `project`; the same bytes for
    the same project and source return the existing dataset. `digest` is the
    file's SHA-256 being computed; `expected_sha256` the one its sender stated
    (DigestMismatch when it differs). `name` defaults to the source and digest.
    `task_index` is the task the file shows: given to a file without a
    task_index column (by default pt's, for pt and pm: `default_task`), or
    renumbering a file of one task. Raises DatasetError (nothing kept) when the
    file is not a valid dataset. `temp` is consumed."""
    store = BlobStore(settings)
    label = label or name or f"the {source} upload"
    known = _Digest(db, project, source, digest, expected_sha256, label)
    try:
        if known.decided():  # a digest already known (a small file) spares a duplicate the read
            return Ingested(_same_task(known.existing, task_index), False)
        others = project_datasets(db, project)  # read once: the default task and the task checks
        flushed = store.flush_soon(temp)
        try:
            desc, _ = scan(temp, Keys(project.action_key, tuple(project.context_keys)),
                           horizon=project.action_horizon, workdir=settings.tmp_dir,
                           max_unpacked_bytes=max(settings.max_upload_bytes, 1) * 4, label=label,
                           task_index=task_index, stop=known.decided,
                           default_task_index=default_task(others, source) if task_index is None else None)
        except Stopped:  # the digest, done meanwhile, showed these bytes already stored: answered below
            pass
        except DatasetError:
            # the digest decides first, as where it was known before the read: a body corrupted in
            # transit is a digest mismatch (not a bad file), and bytes already stored are that dataset
            if not known.settle():
                raise
        if known.settle():
            return Ingested(_same_task(known.existing, task_index), False)
        sha256 = known.sha256
        check_layout(db, project, desc, label)
        check_tasks(others, source, desc, label)
        check_rate(others, desc, project.action_horizon, label)
        flushed.result()  # the file is on disk before its row can say so
        row = Dataset(project_id=project.id, source=source, name=name or f"{source}-{sha256[:12]}", sha256=sha256,
                      size_bytes=size, format=desc.format, n_episodes=desc.n_episodes, n_frames=desc.n_frames,
                      features=desc.features, stats=desc.to_dict(), task_index=desc.task_index, created_by=key_id)
        try:
            with db.write() as s:
                # the blob's lock, also taken by a delete of the last dataset holding these bytes:
                # either that delete counts this row, or the blob is already gone and placed again here
                db.lock(s, blob_lock(sha256))
                # FOR SHARE on PostgreSQL: a project delete (FOR UPDATE) waits for this row, or this for it
                if s.get(Project, project.id, with_for_update={"read": True}) is None:
                    raise ProjectGone(f"project {project.name!r} was deleted while this upload was validated; "
                                      "nothing of it was kept", file=label)
                check_one_source(s, project, source, sha256, label)  # a concurrent upload as another source
                db.lock(s, lock_name(project.id))  # a concurrent upload of the same frames in other bytes
                check_new_episodes(s, project, desc.episode_prints, label)
                store.place(temp, sha256)
                s.add(row)
                s.flush()
                record_prints(s, row, desc.episode_prints)
                if on_created is not None:
                    on_created(s, project, row)
        except IntegrityError:
            # a concurrent retry of the same bytes won the race: answer with its row
            existing = find_existing(db, project.id, source, sha256)
            if existing is None:
                raise
            return Ingested(_same_task(existing, task_index), False)
        return Ingested(row, True)
    finally:
        digest.cancel()  # a no-op once it is done
        temp.unlink(missing_ok=True)


def dataset_out(ds: Dataset, project_name: str) -> dict:
    from .schemas import DatasetOut

    columns = (c for c in DatasetOut.model_fields if c not in ("project", "fps", "tasks", "stats"))
    # the tasks once, beside the statistics: a listing of a project's datasets carries every list
    stats = {k: v for k, v in ds.stats.items() if k != "tasks"}
    return DatasetOut.model_validate({**{c: getattr(ds, c) for c in columns}, "project": project_name,
                                      "stats": stats, "fps": ds.stats.get("fps"), "tasks": ds.stats.get("tasks", [])}
                                     ).model_dump(mode="json")


__all__ = ["DatasetError", "DigestMismatch", "Ingested", "OtherSource", "ProjectGone", "blob_lock", "check_rate",
           "check_tasks", "dataset_out", "default_task", "find_existing", "ingest", "one_task", "project_datasets",
           "release_blob", "task_set"]
