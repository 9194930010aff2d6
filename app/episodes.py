"""One recording, one dataset: an upload whose episodes a dataset of its project already holds in
other bytes (the Parquet file exported from a stored LeRobot folder, a week's collection holding a
session uploaded before) is refused with a 409 naming that dataset and the episodes, and nothing of
it is kept. Kept twice, an episode counts twice in training and can sit on both sides of a held-out
split. The same bytes again are answered before this, by their SHA-256 (`app.ingest`);
`e4p.data.prints` says what makes two episodes the same recording."""

from __future__ import annotations

from sqlalchemy import delete, insert, select

from e4p.data import DatasetError

from .models import Dataset, EpisodePrint, Project

# prints a query asks for at a time: SQLite binds at most 32766 parameters in one statement
PER_QUERY = 1000
# episode numbers a refusal lists, as ranges, before it says how many more
LISTED_RANGES = 8


class RepeatedEpisodes(DatasetError):
    """Episodes a dataset of the project already holds: a 409, and nothing kept."""

    status = 409


def lock_name(project_id: int) -> str:
    """The lock uploads to one project take before they check their prints and record them: on
    PostgreSQL two uploads of the same frames in different bytes hold different blob locks."""
    return f"episodes:{project_id}"


def _ranges(numbers: list[int]) -> str:
    runs: list[list[int]] = []
    for n in sorted(numbers):
        if runs and n == runs[-1][1] + 1:
            runs[-1][1] = n
        else:
            runs.append([n, n])
    shown = ", ".join(f"{a}" if a == b else f"{a}–{b}" for a, b in runs[:LISTED_RANGES])
    return shown + (f" and {len(runs) - LISTED_RANGES} more ranges" if len(runs) > LISTED_RANGES else "")


def held_elsewhere(s, project_id: int, prints: dict[int, str],
                   but: int | None = None) -> dict[int, list[tuple[int, int]]]:
    """The project's datasets (other than `but`) that hold any of these episodes (`prints`: episode
    index → print): dataset id → [(episode here, its episode there)]."""
    digests = sorted(set(prints.values()))
    found: dict[str, tuple[int, int]] = {}  # print → (dataset id, its episode)
    for i in range(0, len(digests), PER_QUERY):
        q = (select(EpisodePrint.digest, EpisodePrint.dataset_id, EpisodePrint.episode)
             .where(EpisodePrint.project_id == project_id, EpisodePrint.digest.in_(digests[i:i + PER_QUERY]))
             .order_by(EpisodePrint.id))
        for digest, dataset_id, episode in s.execute(q if but is None else q.where(EpisodePrint.dataset_id != but)):
            found.setdefault(digest, (dataset_id, episode))
    held: dict[int, list[tuple[int, int]]] = {}
    for mine, digest in prints.items():
        if digest in found:
            dataset_id, theirs = found[digest]
            held.setdefault(dataset_id, []).append((mine, theirs))
    return held


def check_new_episodes(s, project: Project, prints: dict[int, str], label: str) -> None:
    """Raise RepeatedEpisodes where a dataset of `project` holds any of these episodes (`prints`:
    episode index → print). `s` is the write session, holding `lock_name`'s lock."""
    held = held_elsewhere(s, project.id, prints)
    if not held:
        return
    datasets = {d.id: d for d in s.scalars(select(Dataset).where(Dataset.id.in_(held)))}
    shown = {m for pairs in held.values() for m, _ in pairs}  # this file's episodes held elsewhere
    where = "; ".join(f"{len(pairs)} in {datasets[i].source} dataset {i} ({datasets[i].name!r}: this file's "
                      f"{_ranges([m for m, _ in pairs])} are its {_ranges([t for _, t in pairs])})"
                      for i, pairs in sorted(held.items()))
    ids = ", ".join(str(i) for i in sorted(held))
    others = [e for e in prints if e not in shown]
    what = (f"upload the other {len(others)} (this file's {_ranges(others)}) alone, or" if others
            else "to replace what it holds with this file,")
    raise RepeatedEpisodes(
        f"{len(shown)} of this file's {len(prints)} episodes are recordings the project already holds, the same frames in "
        f"other bytes: {where}. Kept twice, an episode counts twice in training and can sit on both sides of a "
        f"held-out split; nothing of this upload was kept: {what} delete dataset{'s' * (len(held) > 1)} {ids} "
        "first", file=label, column="episode_index")


def record_prints(s, dataset: Dataset, prints: dict[int, str]) -> None:
    """Write `dataset`'s episode prints, in place of any it had (a `describe` reading it again)."""
    s.execute(delete(EpisodePrint).where(EpisodePrint.dataset_id == dataset.id))
    if prints:  # into the table, not through the ORM's bulk insert: 18432 rows took 0.19 s that way, 0.13 s so
        s.execute(insert(EpisodePrint.__table__), [{"dataset_id": dataset.id, "project_id": dataset.project_id,
                                                    "episode": e, "digest": d} for e, d in prints.items()])


__all__ = ["RepeatedEpisodes", "check_new_episodes", "held_elsewhere", "lock_name", "record_prints"]
