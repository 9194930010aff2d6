import io
import json
import os
import resource
import subprocess
import sys
import tarfile
import zipfile
from dataclasses import replace

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from e4p.data import (Chunks, DatasetError, Frames, Keys, Normalizer, RunningStats, Stopped, make_chunks, read_chunks,
                      scan, write_lerobot, write_parquet, write_zarr, zip_folder)
from e4p.data.normalize import column_mean_m2, column_min_max

from ..helpers import ROOT, gaussian_frames, make_frames


@pytest.fixture
def frames():
    return make_frames(lengths=[20, 30, 25])


def test_parquet_roundtrip_and_description(tmp_path, frames):
    write_parquet(frames, tmp_path / "a.parquet")
    desc, got = scan(tmp_path / "a.parquet", horizon=5, collect=True)
    assert (desc.format, desc.n_episodes, desc.n_frames, desc.action_dim, desc.context_dim) == ("parquet", 3, 75, 3, 2)
    np.testing.assert_allclose(got.actions, frames.actions)
    np.testing.assert_allclose(desc.action_stats["mean"], frames.actions.mean(0), atol=1e-5)
    np.testing.assert_allclose(desc.action_stats["std"], frames.actions.std(0), atol=1e-5)
    assert desc.features["action"] == {"dtype": "float32", "shape": [3]}  # numpy's names, as LeRobot's info.json
    assert desc.features["episode_index"] == {"dtype": "int64", "shape": [1]}


def test_vectors_written_as_variable_length_lists_are_described_with_their_width(tmp_path, frames):
    # pandas (and most hand-written converters) store a vector column as list<double>, which states no width
    table = pa.table({"action": pa.array(frames.actions.astype(np.float64).tolist()),
                      "observation.state": pa.array(frames.context.tolist()),
                      "episode_index": frames.episode, "frame_index": frames.frame_index,
                      "observation.images.top": pa.array([{"bytes": b"png", "path": None}] * len(frames.episode))})
    pq.write_table(table, tmp_path / "pandas.parquet")
    desc, got = scan(tmp_path / "pandas.parquet", horizon=5, collect=True)
    assert desc.features["action"] == {"dtype": "float64", "shape": [3]}
    assert desc.features["observation.state"] == {"dtype": "float64", "shape": [2]}
    assert desc.features["observation.images.top"]["dtype"].startswith("struct<bytes: binary")
    np.testing.assert_allclose(got.actions, frames.actions, rtol=1e-6)
    assert desc.episode_length == {"min": 20, "max": 30, "mean": 25.0}


def test_a_half_read_scan_collected_as_garbage_inside_threadings_lock_does_not_deadlock(tmp_path):
    # A scan whose batches were refused part-way is left suspended; the garbage collector may
    # finalise it anywhere, once inside threading's lock as a thread started. A read-ahead pool
    # per file, shut down there, joined its thread under that lock: the full suite hung.
    write_parquet(gaussian_frames(8, 20, 2, 1.0, 1), tmp_path / "a.parquet", row_group_size=40)
    script = f"""
import gc, threading
from pathlib import Path
from e4p.data import Keys
from e4p.data.parquet import parquet_batches
_, _, batches = parquet_batches(Path({str(tmp_path / "a.parquet")!r}), Keys(), "a.parquet")
next(batches)  # suspended with the next row group being read ahead
cycle = [batches]
cycle.append(cycle)  # only the collector frees it, as a traceback's frames do
del batches, cycle
with threading._shutdown_locks_lock:  # held where the collector ran in the hang
    gc.collect()
print("collected")
"""
    r = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=30,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0 and "collected" in r.stdout, r.stderr


def test_a_folder_that_is_not_a_dataset_says_what_to_upload_instead(tmp_path, frames):
    write_lerobot(frames, tmp_path / "all" / "day1")
    write_lerobot(frames, tmp_path / "all" / "day2")
    with pytest.raises(DatasetError, match=r"it holds the datasets \['day1', 'day2'\]: upload each one"):
        scan(tmp_path / "all", horizon=5)  # the folder above the datasets
    with pytest.raises(DatasetError, match="a dataset's data/ folder: upload the folder that holds data/ and meta/"):
        scan(tmp_path / "all" / "day1" / "data", horizon=5)
    with pytest.raises(DatasetError, match="data/chunk-XXX folders: upload the folder that holds data/ and meta/, two"):
        scan(tmp_path / "all" / "day1" / "data" / "chunk-000", horizon=5)  # it held ['file-000.parquet']
    with pytest.raises(DatasetError, match=r"it holds \['episodes', 'info.json', 'tasks.parquet'\]"):
        scan(tmp_path / "all" / "day1" / "meta", horizon=5)


def test_a_lerobot_folder_tarred_on_a_mac_reads_without_its_appledouble_files(tmp_path, frames):
    # macOS's tar stores each file's extended attributes as "._<name>" beside it
    root = write_lerobot(frames, tmp_path / "ds")
    for f in [*(root / "data").rglob("*.parquet"), root / "meta" / "info.json"]:
        (f.parent / f"._{f.name}").write_bytes(b"\x00\x05\x16\x07\x00\x02\x00\x00Mac OS X        ")
    (root / "data" / ".DS_Store").write_bytes(b"\x00\x00\x00\x01Bud1")
    with tarfile.open(tmp_path / "ds.tar.gz", "w:gz") as t:
        t.add(root, arcname="ds")
    desc, got = scan(tmp_path / "ds.tar.gz", horizon=5, collect=True, workdir=tmp_path)
    assert desc.n_episodes == 3
    np.testing.assert_allclose(got.actions, frames.actions)


def test_a_lerobot_v21_folder_with_more_episode_files_than_a_process_may_open(tmp_path):
    # v2.1 keeps one file per episode; a process may hold 1024 files open by default
    frames = gaussian_frames(300, 6, 2, 1.0, 1)
    root = write_lerobot(frames, tmp_path / "ds", version="v2.1")
    assert len(list((root / "data").rglob("*.parquet"))) == 300
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (128, hard))
    try:
        desc, got = scan(root, horizon=3, collect=True)
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
    assert desc.n_episodes == 300 and desc.features["action"] == {"dtype": "float32", "shape": [2]}
    np.testing.assert_allclose(got.actions, frames.actions)


@pytest.mark.parametrize("version", ["v3.0", "v2.1"])
@pytest.mark.parametrize("pack", ["folder", "zip", "tar"])
def test_lerobot_folders_and_archives(tmp_path, frames, version, pack):
    root = write_lerobot(frames, tmp_path / "ds", version=version, episodes_per_file=2, task_id=3)
    path = root
    if pack == "zip":
        path = zip_folder(root, tmp_path / "ds.zip")
    elif pack == "tar":
        path = tmp_path / "ds.tar.gz"
        with tarfile.open(path, "w:gz") as t:
            t.add(root, arcname="ds")
    desc, got = scan(path, horizon=5, collect=True, workdir=tmp_path)
    assert desc.format == f"lerobot-{version}" and desc.n_episodes == 3 and desc.has_task_index
    np.testing.assert_allclose(got.actions, frames.actions)
    # context = observation.state then the task index
    np.testing.assert_allclose(got.context[:, :2], frames.context)
    assert (got.context[:, 2] == 3).all()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith("unpack-")] == []  # scratch removed


@pytest.mark.parametrize("unread", ["videos/observation.images.top/chunk-000/file-000.mp4",
                                    ".git/lfs/objects/3f/a1/3fa1c0"])  # a Hub clone's: every file again
@pytest.mark.parametrize("pack", ["zip", "tar"])
def test_lerobot_camera_streams_are_neither_unpacked_nor_counted(tmp_path, frames, pack, unread):
    """A real LeRobot dataset is mostly its MP4s, which e4p never reads: an archive of one within
    the unpack limit by its data alone is read, whatever its videos weigh (before: refused as too big).
    So is a git clone of one from the Hugging Face Hub, whose .git/ holds its files a second time."""
    root = write_lerobot(frames, tmp_path / "ds", version="v3.0")
    video = root / unread
    video.parent.mkdir(parents=True)
    video.write_bytes(np.random.default_rng(0).bytes(2 << 20))  # incompressible, like H.264
    data_bytes = sum(p.stat().st_size for p in root.rglob("*") if p.is_file() and p != video)
    if pack == "zip":
        path = zip_folder(root, tmp_path / "ds.zip")
    else:
        path = tmp_path / "ds.tar"
        with tarfile.open(path, "w") as t:
            t.add(root, arcname="ds")
    desc, got = scan(path, horizon=5, collect=True, workdir=tmp_path, max_unpacked_bytes=data_bytes + 1000)
    assert desc.n_episodes == 3
    np.testing.assert_allclose(got.actions, frames.actions)
    with pytest.raises(DatasetError, match="above the limit"):  # the data itself still counts
        scan(path, horizon=5, workdir=tmp_path, max_unpacked_bytes=data_bytes // 2)


def test_zarr_replay_buffer_zip(tmp_path, frames):
    path = write_zarr(frames, tmp_path / "dataset.zarr.zip")
    desc, got = scan(path, Keys("action", ("observation.state",)), horizon=5, collect=True, workdir=tmp_path)
    assert desc.format == "zarr" and desc.n_episodes == 3
    np.testing.assert_allclose(got.actions, frames.actions)
    np.testing.assert_array_equal(got.frame_index[:21], np.r_[np.arange(20), 0])


def test_zarr_with_camera_frames_in_a_codec_not_installed_reads_its_numeric_arrays(tmp_path, frames):
    # UMI stores camera0_rgb JPEG-XL-compressed (imagecodecs, registered by UMI's own code);
    # a store with consolidated metadata (.zmetadata) lists that codec for the whole group.
    import zarr

    store = tmp_path / "umi.zarr"
    write_zarr(frames, store)
    cam = zarr.open_group(str(store), mode="r+")["data"].create_array(
        "camera0_rgb", shape=(75, 4, 4, 3), dtype="u1", chunks=(1, 4, 4, 3))
    cam[:] = 7
    zarray = store / "data" / "camera0_rgb" / ".zarray"
    zarray.write_text(json.dumps({**json.loads(zarray.read_text()),
                                  "compressor": {"id": "imagecodecs_jpegxl", "level": 99}}))
    # consolidated by hand: zarr's own consolidate_metadata would need the codec too
    docs = {str(p.relative_to(store)): json.loads(p.read_text())
            for p in store.rglob(".z*") if p.name in (".zgroup", ".zarray", ".zattrs")}
    (store / ".zmetadata").write_text(json.dumps({"metadata": docs, "zarr_consolidated_format": 1}))
    packed = zip_folder(store, tmp_path / "umi.zarr.zip", top=False, compress=False)
    desc, got = scan(packed, Keys("action", ("observation.state",)), horizon=5, collect=True, workdir=tmp_path)
    assert desc.format == "zarr" and desc.n_episodes == 3 and set(desc.features) == {"action", "state"}
    np.testing.assert_allclose(got.actions, frames.actions)
    with pytest.raises(DatasetError, match="no data/robot0_eef_pos") as e:  # named as uploaded, not as unpacked
        scan(packed, Keys("action", ("robot0_eef_pos",)), horizon=5, workdir=tmp_path, label="station3.zarr.zip")
    assert e.value.file == "station3.zarr.zip"
    with pytest.raises(DatasetError, match=r"cannot open data/camera0_rgb \(codec not available"):
        scan(store, Keys("action", ("camera0_rgb",)), horizon=5)
    (store / "data" / "action" / "0.0").write_bytes(b"not blosc")  # a damaged chunk
    with pytest.raises(DatasetError, match="cannot read rows 0–75") as e:
        scan(store, Keys("action", ("observation.state",)), horizon=5)
    assert e.value.row == 0


def _without_timestamps(path):
    pq.write_table(pq.read_table(path).drop(["timestamp"]), path)
    return path


@pytest.mark.parametrize("write, fps", [
    (lambda f, p: write_parquet(f, p / "a.parquet", fps=60), 60.0),  # the timestamp column
    (lambda f, p: write_lerobot(f, p / "ds", version="v2.1", fps=15), 15.0),  # meta/info.json
    (lambda f, p: write_lerobot(f, p / "ds", version="v3.0", fps=50), 50.0),
    (lambda f, p: write_zarr(f, p / "b.zarr.zip", fps=10), 10.0),  # data/timestamp
    (lambda f, p: write_zarr(f, p / "b.zarr.zip"), None),  # a buffer without times: not known
    (lambda f, p: _without_timestamps(write_parquet(f, p / "a.parquet")), None),
])
def test_the_frame_rate_comes_from_info_json_or_the_timestamps(tmp_path, frames, write, fps):
    desc, _ = scan(write(frames, tmp_path), Keys("action", ("observation.state",)), horizon=5, workdir=tmp_path)
    assert desc.fps == fps and desc.notes == []


def test_the_declared_rate_wins_and_timestamps_that_cannot_give_one_give_none(tmp_path, frames):
    ds = write_lerobot(frames, tmp_path / "ds", fps=30)
    info = json.loads((ds / "meta" / "info.json").read_text())
    (ds / "meta" / "info.json").write_text(json.dumps({**info, "fps": 25}))
    assert scan(ds, horizon=5)[0].fps == 25.0
    (ds / "meta" / "info.json").write_text("[]")  # valid JSON, but not LeRobot's (was an AttributeError, a 500)
    with pytest.raises(DatasetError, match="meta/info.json is not a JSON object"):
        scan(ds, horizon=5)

    table = pq.read_table(write_parquet(frames, tmp_path / "a.parquet", fps=30))
    rng = np.random.default_rng(0)
    jitter = table["timestamp"].to_numpy() + rng.uniform(-0.004, 0.004, table.num_rows)  # a teleop rig's clock
    pq.write_table(table.set_column(2, "timestamp", pa.array(jitter)), tmp_path / "b.parquet")
    assert abs(scan(tmp_path / "b.parquet", horizon=5)[0].fps - 30) < 0.5

    # wall-clock seconds stored as float32 round to 128 s: an episode of one second has no duration
    wall = (1.76e9 + frames.frame_index / 30 + frames.episode * 10).astype(np.float32)
    pq.write_table(table.set_column(2, "timestamp", pa.array(wall)), tmp_path / "c.parquet")
    desc, _ = scan(tmp_path / "c.parquet", horizon=5)
    assert desc.fps is None and desc.notes == ["timestamps do not increase within every episode: the frame rate "
                                               "is not known"]
    # one episode at another rate than the rest: which is the dataset's is not known
    mixed = np.where(frames.episode == 1, frames.frame_index / 60, frames.frame_index / 30)
    pq.write_table(table.set_column(2, "timestamp", pa.array(mixed)), tmp_path / "d.parquet")
    desc, _ = scan(tmp_path / "d.parquet", horizon=5)
    assert desc.fps is None and desc.notes == ["episodes' timestamps give rates from 30 to 60 fps: the frame rate "
                                               "is not known"]


def test_a_dataset_whose_episodes_are_short_for_the_horizon_says_so(tmp_path):
    path = write_parquet(make_frames(lengths=[12, 10, 11]), tmp_path / "a.parquet")
    assert scan(path, horizon=10)[0].notes == [
        "82% of this dataset's action chunks run past their episode's end (padded with its last action): its "
        "episodes average 11 frames against chunks of 10, and t_pm and t_tm are read from the 18% inside them"]  # 3 × 9 of 33
    assert scan(path, horizon=6)[0].notes == []  # 15 of 33


def test_a_dataset_whose_context_never_changes_says_so(tmp_path):
    # a pt dataset like it gave no word at upload; auto_diagnose then never queued diagnose_tm (it
    # refuses such a probe), and a station learnt why only by asking for it by name
    frames = make_frames()
    still = replace(frames, context=np.tile(np.float32([0.5, -1.0]), (len(frames.context), 1)))
    (note,) = scan(write_parquet(still, tmp_path / "a.parquet"), horizon=5)[0].notes
    assert note.startswith("its context (observation.state) is the same in every frame: ") and "t_tm cannot" in note
    # one dimension that moves is context enough
    moving = still.context.copy()
    moving[:, 1] = frames.context[:, 1]
    assert scan(write_parquet(replace(still, context=moving), tmp_path / "b.parquet"), horizon=5)[0].notes == []


def test_a_given_task_fills_a_file_without_task_index_and_renumbers_a_file_of_one_task(tmp_path, frames):
    keys = Keys("action", ("observation.state",))
    umi = write_zarr(frames, tmp_path / "umi.zarr.zip")
    lerobot = write_lerobot(frames, tmp_path / "ds", task_id=1)
    desc, got = scan(umi, keys, horizon=5, collect=True, workdir=tmp_path, task_index=4)
    assert desc.has_task_index and desc.task_index == 4 and desc.context_dim == 3
    np.testing.assert_array_equal(got.context, np.c_[frames.context, np.full(75, 4.0)])
    assert desc.context_stats["min"][-1] == desc.context_stats["max"][-1] == 4.0
    desc, got = scan(lerobot, keys, horizon=5, collect=True, task_index=4)  # LeRobot's task 1 is our task 4
    assert desc.has_task_index and desc.task_index == 4 and (got.context[:, 2] == 4).all()
    assert desc.context_stats["min"][-1] == desc.context_stats["max"][-1] == 4.0
    # a default only fills a file without the column: the LeRobot file keeps its own task
    desc, got = scan(lerobot, keys, horizon=5, collect=True, default_task_index=4)
    assert desc.has_task_index and desc.task_index is None and (got.context[:, 2] == 1).all()
    desc, got = scan(umi, keys, horizon=5, collect=True, workdir=tmp_path, default_task_index=4)
    assert desc.task_index == 4 and (got.context[:, 2] == 4).all()
    bare, _ = scan(umi, keys, horizon=5, workdir=tmp_path)
    assert not bare.has_task_index and bare.task_index is None and bare.context_dim == 2
    mixed = write_parquet(frames, tmp_path / "mixed.parquet", task_index=np.where(frames.episode == 2, 5, 1))
    assert scan(mixed, keys, horizon=5)[0].task_index is None  # its own two tasks, as they are
    # renumbered from the task given: its lowest task (1) becomes 4, the others keep their places above it
    desc, got = scan(mixed, keys, horizon=5, collect=True, task_index=4)
    np.testing.assert_array_equal(got.context[:, 2], np.where(frames.episode == 2, 8, 4))
    assert desc.task_index == 4 and [(t["task_index"], t["episodes"]) for t in desc.tasks] == [(4, 2), (8, 1)]
    # chunks of a LeRobot pt and a UMI pm line up: one context width, the one task
    both = read_chunks([lerobot, umi], keys, 5, task_index=[None, 1], workdir=tmp_path)
    assert both.context.shape[1] == 3 and set(both.context[:, 2].tolist()) == {1.0}
    with pytest.raises(ValueError, match="2 paths but 1 task"):
        read_chunks([lerobot, umi], keys, 5, task_index=[1])


def _write_table(path, **cols):
    pq.write_table(pa.table(cols), path)


@pytest.mark.parametrize("action,context,message", [
    ("action", ("observation.state", "action"), "cannot also be context"),
    ("action", ("observation.state",) * 2, "more than once"),
    ("action", ("task_index",), "added to the context by itself"),
    ("action", ("index",), "only number the recording"),
])
def test_keys_that_would_leak_the_action_or_bookkeeping_into_the_context_are_refused(action, context, message):
    with pytest.raises(ValueError, match=message):
        Keys(action, context)
    assert Keys("action", ("observation.state", "frame_index")).context == ("observation.state", "frame_index")


@pytest.mark.parametrize("case,expect", [
    ("nan", ("value is NaN or infinite", "action", 7)),
    ("inf_ctx", ("value is NaN or infinite", "observation.state", 3)),
    ("beyond_float32", ("or beyond float32's ±3.4e38", "action", 2)),  # finite, and said "NaN or infinite" alone
    ("gap", ("frame gap in episode 0", "frame_index", 5)),
    ("no_action", ("required column is missing", "action", None)),
    ("short", ("episode 0 has 10 frames, fewer than one action chunk", "episode_index", 0)),
    ("interleaved", ("continues after other episodes", "episode_index", 15)),
    ("ragged", ("vector of length 2", "action", 4)),
    ("half_episode", ("0.5 is not a whole number: episode_index numbers the recording", "episode_index", 10)),
    ("nested", ("(a list of lists a frame: flatten each frame's value to one list of numbers", "action", None)),
])
def test_invalid_parquet_names_column_and_row(tmp_path, case, expect):
    n = 20
    act = np.random.default_rng(0).normal(size=(n, 3)).astype(np.float32)
    ctx = np.zeros((n, 2), np.float32)
    ep = np.r_[np.zeros(10), np.ones(10)].astype(np.int64)
    fr = np.r_[np.arange(10), np.arange(10)].astype(np.int64)
    horizon = 5
    if case == "nan":
        act[7, 1] = np.nan
    if case == "inf_ctx":
        ctx[3, 0] = np.inf
    if case == "gap":
        fr[5:10] += 1
    if case == "short":
        horizon = 12
    if case == "interleaved":
        ep[15:] = 0
        fr[15:] = np.arange(10, 15)
    cols = {"action": [list(a) for a in act], "observation.state": [list(c) for c in ctx],
            "episode_index": ep, "frame_index": fr}
    if case == "ragged":
        cols["action"][4] = [1.0, 2.0]
    if case == "beyond_float32":
        cols["action"][2] = [1e300, 0.0, 0.0]
    if case == "half_episode":  # read as episode 0, the episode before it
        cols["episode_index"] = np.r_[np.zeros(10), np.full(10, 0.5)]
    if case == "no_action":
        cols.pop("action")
    if case == "nested":  # a [3, 1] value a frame
        cols["action"] = [[[float(x)] for x in a] for a in act]
    _write_table(tmp_path / "bad.parquet", **cols)
    with pytest.raises(DatasetError) as e:
        scan(tmp_path / "bad.parquet", horizon=horizon)
    msg, column, row = expect
    assert msg in str(e.value) and e.value.column == column and e.value.row == row and e.value.file == "bad.parquet"


@pytest.mark.parametrize("first", [2**24, 1_700_000_000_000])  # past float32's whole numbers; a time in ms
def test_episode_ids_past_float32s_whole_numbers_stay_apart(tmp_path, first):
    """Episode ids were read through float32: 2**24 and 2**24 + 1 became one episode (a frame gap),
    and ids made of a recording's time in ms merged the episodes of two minutes."""
    ids = np.r_[np.full(10, first), np.full(10, first + 1), np.full(10, first + 60_000)].astype(np.int64)
    _write_table(tmp_path / "big.parquet", action=[[float(i)] for i in range(30)],
                 **{"observation.state": [[0.0]] * 30}, episode_index=ids, frame_index=np.tile(np.arange(10), 3))
    desc, frames = scan(tmp_path / "big.parquet", horizon=4, collect=True)
    assert desc.n_episodes == 3 and frames.episode.tolist() == ids.tolist()


def test_truncated_and_garbage_files(tmp_path, frames):
    write_parquet(frames, tmp_path / "a.parquet")
    data = (tmp_path / "a.parquet").read_bytes()
    (tmp_path / "t.parquet").write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="not a readable Parquet file"):
        scan(tmp_path / "t.parquet")
    (tmp_path / "g.bin").write_bytes(b"hello world")
    with pytest.raises(DatasetError, match="not a Parquet file, zip or tar"):
        scan(tmp_path / "g.bin")
    (tmp_path / "e.bin").write_bytes(b"")
    with pytest.raises(DatasetError, match="empty"):
        scan(tmp_path / "e.bin")


def test_a_row_group_that_would_decode_past_the_limit_is_refused_from_its_footer(tmp_path, monkeypatch):
    # constant values compress to nothing: 11 MB of Parquet held 10M frames in one row group, 0.64 GB
    # decoded, and the reader took 2.4 GB to refuse it (an upload of a few hundred MB, the API's memory)
    import e4p.data.batch as batch
    import e4p.data.parquet as parquet

    monkeypatch.setattr(parquet, "MAX_ROW_GROUP_BYTES", 2**20)  # the same rule at a test's scale
    n = 20_000
    table = pa.table({"action": pa.FixedSizeListArray.from_arrays(pa.array(np.zeros(n * 14, np.float32)), 14),
                      "observation.state": pa.array([[0.0, 0.0]] * n, pa.list_(pa.float32())),
                      "episode_index": np.zeros(n, np.int64), "frame_index": np.arange(n)})
    pq.write_table(table, tmp_path / "one.parquet", row_group_size=n)
    assert (tmp_path / "one.parquet").stat().st_size < 2**20 // 4  # small on disk
    with pytest.raises(DatasetError, match=r"row group 0 holds 20000 rows, 0.0 GiB once decoded, above the 1 MiB"):
        scan(tmp_path / "one.parquet", horizon=5)
    pq.write_table(table, tmp_path / "groups.parquet", row_group_size=2000)  # as the message says to write it
    desc, _ = scan(tmp_path / "groups.parquet", horizon=5)
    assert desc.n_frames == n
    # in row groups of any size, a file may not decode to 200 times its bytes (as an archive's entries)
    monkeypatch.setattr(parquet, "MAX_ROW_GROUP_BYTES", 2**29)
    monkeypatch.setattr(batch, "BOMB_FLOOR", 2**20)
    zeros = table.set_column(3, "frame_index", pa.array(np.zeros(n, np.int64)))
    pq.write_table(pa.concat_tables([zeros] * 10), tmp_path / "bomb.parquet", row_group_size=50_000,
                   compression="zstd")
    with pytest.raises(DatasetError, match=r"200000 rows, 0.0 GiB once decoded from \d+ bytes: refusing it as a "
                                           "likely decompression bomb"):
        scan(tmp_path / "bomb.parquet", horizon=5)


def _declared_zarr(path, n, *, chunks=100_000, episodes=None):
    """A replay buffer's metadata alone: arrays of n frames whose chunks were never written (each reads
    as the fill value), as a few KB of JSON declare them."""
    import zarr

    g = zarr.open_group(str(path), mode="w", zarr_format=2)
    d, m = g.create_group("data"), g.create_group("meta")
    d.create_array("action", shape=(n, 14), chunks=(chunks, 14), dtype="float32", fill_value=0.0)
    d.create_array("state", shape=(n, 2), chunks=(chunks, 2), dtype="float32", fill_value=0.0)
    if episodes is None:
        m.create_array("episode_ends", data=np.array([n]))
    else:
        m.create_array("episode_ends", shape=(episodes,), chunks=(1_000_000,), dtype="int64", fill_value=n)
    return path


@pytest.mark.parametrize("store,says", [
    # 76 KB of store declared 50M frames, and the scan took 1.25 GB; 20M here, 1.2 GiB decoded
    (dict(n=20_000_000), "declares 20000000 frames, 1.2 GiB once decoded, from 640 bytes of data/action, "
                         "data/state: refusing it as a likely decompression bomb"),  # the bytes: their .zarray
    (dict(n=20_000_000, chunks=20_000_000), "data/action is stored in chunks of [20000000, 14], 1068 MiB each"),
    (dict(n=100, episodes=20_000_000), "meta/episode_ends has shape [20000000]: a list of at most 10000000"),
])
def test_a_replay_buffer_declaring_far_more_than_it_holds_is_refused_before_it_is_read(tmp_path, store, says):
    path = _declared_zarr(tmp_path / "buffer.zarr", **store)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(DatasetError) as e:
        scan(path, Keys("action", ("observation.state",)), horizon=5)
    assert says in str(e.value), str(e.value)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 100_000  # KiB: nothing of it decoded


def test_a_replay_buffers_episodes_and_frames_are_read_batch_by_batch(tmp_path, monkeypatch):
    import e4p.data.replay_buffer as replay_buffer

    monkeypatch.setattr(replay_buffer, "BATCH_ROWS", 7)  # batches that cut episodes anywhere
    frames = make_frames()
    desc, got = scan(write_zarr(frames, tmp_path / "b.zarr.zip"), Keys("action", ("observation.state",)),
                     horizon=5, collect=True, workdir=tmp_path)
    np.testing.assert_array_equal(got.episode, frames.episode - frames.episode.min())
    np.testing.assert_array_equal(got.frame_index, frames.frame_index)
    np.testing.assert_allclose(got.actions, frames.actions)


def test_a_dataset_cloned_without_git_lfs_says_to_pull_its_files(tmp_path, frames):
    # `git clone https://huggingface.co/datasets/…` where git-lfs is not installed leaves a pointer
    # of three lines in place of each Parquet file; it read as "Parquet magic bytes not found"
    pointer = (b"version https://git-lfs.github.com/spec/v1\n"
               b"oid sha256:4d7a214614ab2935c943f9e0ff69d22eadbb8f32b1258daaa5e2ca24d17e2393\nsize 48213\n")
    root = write_lerobot(frames, tmp_path / "ds", version="v3.0")
    for f in (root / "data").rglob("*.parquet"):
        f.write_bytes(pointer)
    (tmp_path / "one.parquet").write_bytes(pointer)  # and one file uploaded on its own
    for path, label in ((root, "data/chunk-000/file-000.parquet"), (tmp_path / "one.parquet", "one.parquet")):
        with pytest.raises(DatasetError, match="a Git LFS pointer, not the file it stands for") as e:
            scan(path, horizon=5)
        assert "git lfs pull" in str(e.value) and e.value.file == label


@pytest.mark.parametrize("member", ["../evil.parquet", "/etc/evil.parquet", "a/../../evil.parquet"])
def test_zip_with_escaping_paths_is_refused(tmp_path, member):
    with zipfile.ZipFile(tmp_path / "x.zip", "w") as zf:
        zf.writestr(member, b"x")
    with pytest.raises(DatasetError, match="absolute path|climbs out"):
        scan(tmp_path / "x.zip", workdir=tmp_path / "w")
    assert not (tmp_path / "evil.parquet").exists()


@pytest.mark.parametrize("pack", ["zip", "tar"])
def test_an_archive_holding_one_path_as_a_file_and_a_folder_is_refused(tmp_path, pack):
    entries = {"ds/meta/info.json": b"{}", "ds/data": b"x", "ds/data/chunk-000/file-000.parquet": b"y"}
    path = tmp_path / f"clash.{pack}"
    if pack == "zip":
        with zipfile.ZipFile(path, "w") as zf:
            for name, data in entries.items():
                zf.writestr(name, data)
    else:
        with tarfile.open(path, "w") as tf:
            for name, data in entries.items():
                info = tarfile.TarInfo(name)
                info.size = len(data)
                tf.addfile(info, io.BytesIO(data))
    (tmp_path / "w").mkdir()
    with pytest.raises(DatasetError, match="'ds/data/chunk-000/file-000.parquet' lies in 'ds/data', which the "
                                           "archive also holds as a file"):
        scan(path, workdir=tmp_path / "w")
    assert list((tmp_path / "w").iterdir()) == []


def test_zip_bomb_is_refused_before_unpacking(tmp_path):
    with zipfile.ZipFile(tmp_path / "bomb.zip", "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("data/chunk-000/file-000.parquet", b"\0" * (50 * 2**20))
    (tmp_path / "w").mkdir()
    with pytest.raises(DatasetError, match="zip bomb|above the limit"):
        scan(tmp_path / "bomb.zip", workdir=tmp_path / "w", max_unpacked_bytes=10 * 2**20)
    assert list((tmp_path / "w").iterdir()) == []


def test_chunks_pad_with_last_action_and_mask(frames):
    c = make_chunks(frames, horizon=4)
    assert c.actions.shape == (75, 4, 3) and c.context.shape == (75, 2)
    last = 19  # last frame of episode 0
    np.testing.assert_array_equal(c.actions[last], np.repeat(frames.actions[last][None], 4, 0))
    np.testing.assert_array_equal(c.mask[last], [True, False, False, False])
    np.testing.assert_array_equal(c.actions[3], frames.actions[3:7])
    assert c.mask[:17].all()


def test_frames_and_chunks_print_what_they_hold_not_their_arrays(frames):
    # the generated reprs printed every array: pages of numbers in a notebook for one dataset
    assert repr(frames) == "Frames(75 frames in 3 episodes, action_dim 3, context_dim 2)"
    c = make_chunks(frames, horizon=4)
    # 3 chunks of each episode start within 3 frames of its end
    assert repr(c) == ("Chunks(75 chunks of horizon 4 from 3 episodes, action_dim 3, context_dim 2, 9 run past "
                       "their episode's end)")


def written_out(frames, horizon, stride=1):
    """Chunks as the definition writes them: chunk i is actions i..i+H-1 of its episode, the
    final action repeated past its end (masked), one chunk every `stride` frames."""
    acts, masks = [], []
    for _, lo, hi in frames.episode_bounds():
        for i in range(lo, hi, stride):
            steps = np.arange(i, i + horizon)
            acts.append(frames.actions[np.minimum(steps, hi - 1)])
            masks.append(steps < hi)
    return np.stack(acts), np.stack(masks)


@pytest.mark.parametrize("horizon,stride", [(1, 1), (4, 1), (7, 3), (40, 1)])
def test_chunks_read_from_the_frames_are_the_chunks_written_out(frames, horizon, stride):
    c = make_chunks(frames, horizon, stride)
    want_a, want_m = written_out(frames, horizon, stride)
    np.testing.assert_array_equal(c.actions, want_a)
    np.testing.assert_array_equal(c.mask, want_m)
    assert c.shape == want_a.shape
    # a job's chunks hold their frames once, not H times: the dataset's own action array
    assert np.shares_memory(c.frames, frames.actions) and c.frames.nbytes == frames.actions.nbytes
    some = np.array([len(c) - 1, 0, 5, 5])
    np.testing.assert_array_equal(c.take(some), want_a[some])
    sub = c.subset(some)
    assert sub.frames is c.frames
    np.testing.assert_array_equal(sub.actions, want_a[some])
    np.testing.assert_array_equal(sub.mask, want_m[some])
    # each frame counted once per valid chunk step that reads it
    np.testing.assert_array_equal(c.step_counts(), np.bincount(c.rows()[c.mask], minlength=len(c.frames)))


def test_chunks_from_arrays_keep_their_actions_and_take_only_a_padding_mask():
    a = np.random.default_rng(0).normal(size=(5, 3, 2)).astype(np.float32)
    c = Chunks.from_arrays(a)
    np.testing.assert_array_equal(c.actions, a)
    mask = np.array([[1, 1, 1], [1, 1, 0], [1, 0, 0], [1, 1, 1], [1, 1, 0]], bool)
    c = Chunks.from_arrays(a, mask=mask)
    np.testing.assert_array_equal(c.mask, mask)
    np.testing.assert_array_equal(c.actions[1], a[1, [0, 1, 1]])  # padded with its last valid action
    with pytest.raises(ValueError, match="valid steps, then its padding"):
        Chunks.from_arrays(a, mask=np.array([[1, 0, 1]] * 5, bool))
    with pytest.raises(ValueError, match=r"mask must be \[N, H\] = \(5, 3\), got shape \(5,\)"):
        Chunks.from_arrays(a, mask=np.ones(5, bool))
    # a NaN reached diagnose_pm, which said its classifier diverged on pm's scale
    bad = a.copy()
    bad[3, 1, 0] = np.nan
    with pytest.raises(ValueError, match="actions hold NaN or infinite values, first in chunk 3"):
        Chunks.from_arrays(bad)
    with pytest.raises(ValueError, match="context hold NaN or infinite values, first in chunk 2"):
        Chunks.from_arrays(a, context=np.array([[0.0], [1.0], [np.inf], [0.0], [0.0]]))
    with pytest.raises(ValueError, match="beyond float32"), np.errstate(over="ignore"):
        Chunks.from_arrays(np.full((2, 3, 2), 1e39))  # finite in float64


@pytest.mark.parametrize("quantile_rows", [1_000_000, 50])
def test_a_weighted_fit_is_the_fit_of_the_rows_repeated(quantile_rows):
    rng = np.random.default_rng(3)
    x = (rng.normal(size=(300, 4)) * [1, 10, 0.1, 1] + [0, 1e3, 0, -5]).astype(np.float32)
    w = rng.integers(0, 6, 300)
    got = Normalizer.fit(x, weights=w, quantile_rows=quantile_rows, seed=1)
    want = Normalizer.fit(np.repeat(x, w, 0), quantile_rows=quantile_rows, seed=1)
    assert got.count == want.count == w.sum()
    np.testing.assert_array_equal(got.q01, want.q01)  # the same rows drawn, then the same sort
    np.testing.assert_array_equal(got.q99, want.q99)
    np.testing.assert_allclose(got.mean, want.mean, rtol=1e-12)
    np.testing.assert_allclose(got.std, want.std, rtol=1e-9)
    with pytest.raises(ValueError, match="one per row"):
        Normalizer.fit(x, weights=w[:-1])


def test_chunks_on_a_device_gather_the_chunks_written_out(frames):
    import torch

    from e4p.batches import DeviceChunks

    c = make_chunks(frames, 6)
    on = DeviceChunks(c)
    idx = torch.tensor([0, 19, 20, len(c) - 1, 19])
    np.testing.assert_array_equal(on[idx].numpy(), c.actions[idx.numpy()])
    np.testing.assert_array_equal(on.mask(idx).numpy(), c.mask[idx.numpy()])
    doubled = DeviceChunks(c, c.frames * 2)
    np.testing.assert_array_equal(doubled[idx].numpy(), 2 * c.actions[idx.numpy()])


def test_chunks_concat_keeps_episodes_distinct():
    a = Chunks.from_arrays(np.zeros((4, 2, 1)), episode=[0, 0, 1, 1])
    b = Chunks.from_arrays(np.ones((2, 2, 1)), episode=[0, 1])
    c = Chunks.concat([a, b])
    assert len(np.unique(c.episode)) == 4


@pytest.mark.parametrize("n", [1, 63, 64, 65, 1000])
@pytest.mark.parametrize("d", [0, 1, 14])
def test_column_statistics_match_float64_two_pass(n, d):
    # joint-angle-like data: |mean| ≫ std, where Σx² − n·mean² loses the variance
    x = (np.random.default_rng(n * 31 + d).normal(size=(n, d)) * 1e-2 + 1e3).astype(np.float32)
    lo, hi = column_min_max(x)
    mean, m2 = column_mean_m2(x)
    x64 = x.astype(np.float64)
    np.testing.assert_array_equal(lo, x.min(0) if d else np.zeros(0))
    np.testing.assert_array_equal(hi, x.max(0) if d else np.zeros(0))
    np.testing.assert_allclose(mean, x64.mean(0) if d else np.zeros(0), rtol=1e-14)
    np.testing.assert_allclose(m2, ((x64 - x64.mean(0)) ** 2).sum(0) if d else np.zeros(0), rtol=1e-9, atol=1e-12)
    # strided input (a column slice) gives the same numbers
    wide = np.concatenate([x, x], axis=1)[:, :d]
    np.testing.assert_array_equal(column_mean_m2(wide)[1], m2)


def test_running_stats_merge_batches_exactly():
    x = np.random.default_rng(0).normal(5, 0.1, (5000, 3)).astype(np.float32)
    rs = RunningStats(3)
    for lo in range(0, 5000, 777):  # uneven batches
        rs.update(x[lo:lo + 777])
    x64 = x.astype(np.float64)
    out = rs.summary()
    assert out["count"] == 5000
    np.testing.assert_allclose(out["mean"], x64.mean(0), rtol=1e-13)
    np.testing.assert_allclose(out["std"], x64.std(0), rtol=1e-9)
    np.testing.assert_array_equal(out["min"], x.min(0))
    np.testing.assert_array_equal(out["max"], x.max(0))


def _in_row_groups(path, act: np.ndarray, length: int = 30, group: int = 25) -> None:
    """`act` [n, 3] as a Parquet file of row groups of `group` frames and episodes of `length`."""
    n = len(act)
    table = pa.table({"action": pa.FixedSizeListArray.from_arrays(pa.array(act.ravel()), 3),
                      "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(act[:, :2].ravel()), 2),
                      "episode_index": np.arange(n) // length, "frame_index": np.arange(n) % length})
    pq.write_table(table, path, row_group_size=group)


def test_many_row_groups_read_ahead_keep_rows_and_episodes(tmp_path):
    # row groups of 25 frames, episodes of 30: episodes straddle groups, read one group ahead
    act = np.random.default_rng(0).normal(size=(300, 3)).astype(np.float32)
    _in_row_groups(tmp_path / "ok.parquet", act)
    desc, frames = scan(tmp_path / "ok.parquet", horizon=30, collect=True)
    assert desc.n_episodes == 10 and desc.episode_length == {"min": 30, "max": 30, "mean": 30.0}
    np.testing.assert_array_equal(frames.actions, act)
    act[261, 2] = np.nan  # in the 11th of 12 row groups
    _in_row_groups(tmp_path / "bad.parquet", act)
    with pytest.raises(DatasetError) as e:
        scan(tmp_path / "bad.parquet", horizon=30)
    assert e.value.row == 261 and e.value.column == "action"


def test_a_scan_asks_to_stop_before_each_batch_and_stops_when_told(tmp_path):
    # what an upload's digest, computed beside the scan, uses to end a duplicate's read early
    _in_row_groups(tmp_path / "ok.parquet", np.random.default_rng(0).normal(size=(300, 3)).astype(np.float32))
    asked = []
    desc, _ = scan(tmp_path / "ok.parquet", horizon=30, stop=lambda: asked.append(1) and False)
    assert len(asked) == 12 and desc.n_frames == 300  # one batch per row group of 25
    asked.clear()
    with pytest.raises(Stopped):
        scan(tmp_path / "ok.parquet", horizon=30, stop=lambda: asked.append(1) or len(asked) == 4)
    assert len(asked) == 4


def test_normalizer_modes():
    x = np.random.default_rng(0).normal(3, 2, (10000, 2))
    n = Normalizer.fit(x)
    z = n.normalize(x)
    np.testing.assert_allclose(z.mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(z.std(0), 1, atol=1e-4)
    np.testing.assert_allclose(n.denormalize(z), x, atol=1e-4)
    q = Normalizer.fit(x, mode="quantile")
    zq = q.normalize(x)
    np.testing.assert_allclose(np.quantile(zq, [0.01, 0.99], axis=0), [[-1, -1], [1, 1]], atol=1e-5)
    assert Normalizer.from_dict(q.to_dict()).to_dict() == q.to_dict()


def test_normalising_in_blocks_gives_the_whole_arrays_float64_answer_and_fills_out(monkeypatch):
    import e4p.data.normalize as normalize

    x = np.random.default_rng(1).normal(1000, 0.01, (7, 5, 3)).astype(np.float32)  # mm-scale spread at 1 m
    n = Normalizer.fit(x.reshape(-1, 3))
    whole = ((x.astype(np.float64) - n.mean) / n.std).astype(np.float32)
    monkeypatch.setattr(normalize, "_BLOCK_ROWS", 4)  # 35 rows in 9 blocks, the last one short
    np.testing.assert_array_equal(n.normalize(x), whole)
    out = np.zeros((9, 5, 3), np.float32)
    middle = out[1:8]
    assert n.normalize(x, out=middle) is middle
    np.testing.assert_array_equal(out[1:8], whole)
    assert (out[0] == 0).all() and (out[8] == 0).all()
    with pytest.raises(ValueError, match="C-contiguous float32"):  # a strided view would be written into a copy
        n.normalize(x, out=np.zeros((7, 10, 3), np.float32)[:, ::2])
    np.testing.assert_allclose(n.denormalize(whole), x, rtol=1e-6)


def test_chunks_of_several_datasets_are_each_ones_chunks_with_distinct_episodes(tmp_path):
    parts = [make_frames(lengths=[9, 6], seed=1), make_frames(lengths=[7], seed=2), make_frames(lengths=[5, 8], seed=3)]
    paths = [write_parquet(f, tmp_path / f"{i}.parquet") for i, f in enumerate(parts)]
    got = read_chunks(paths, Keys(), 4)
    want = Chunks.concat([make_chunks(f, 4) for f in parts])
    for name in ("actions", "context", "episode", "mask"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
    assert list(np.unique(got.episode)) == [0, 1, 2, 3, 4]
    # one dataset by its path alone: its characters were read as paths, "/" first ("not a LeRobot
    # dataset folder; it holds ['bin', 'boot', ...]")
    for one in (str(paths[1]), paths[1]):
        np.testing.assert_array_equal(read_chunks(one, Keys(), 4).actions, make_chunks(parts[1], 4).actions)
    for bad, says in ((dict(paths=[]), "needs the path of at least one dataset"),
                      (dict(horizon=2.5), "horizon must be a whole number of frames, at least 1, got 2.5"),
                      (dict(task_index=[-1]), "task_index must be a whole number, at least 0, got -1")):
        with pytest.raises(ValueError, match=says):
            read_chunks(**{"paths": paths[:1], "keys": Keys(), "horizon": 4, **bad})


@pytest.mark.parametrize("mode", ["meanstd", "quantile"])
def test_a_dimension_constant_in_pt_is_shifted_not_blown_up(mode):
    # pt's task_index is 0 throughout; tm's 1 must stay 1 away from it, not become 1/ε = 1e6
    pt = np.column_stack([np.random.default_rng(0).normal(3, 2, 1000), np.zeros(1000), np.full(1000, 7.0)])
    n = Normalizer.fit(pt, mode=mode)
    z = n.normalize(np.array([[3.0, 1.0, 9.0]]))
    np.testing.assert_allclose(z[0, 1:], [1.0, 2.0], atol=1e-6)
    np.testing.assert_allclose(n.normalize(pt)[:, 1:], 0.0, atol=1e-6)
    np.testing.assert_allclose(n.denormalize(z), [[3.0, 1.0, 9.0]], atol=1e-5)


def test_zip_folder_is_deterministic_so_a_rezipped_folder_deduplicates(tmp_path, frames):
    import os
    import time

    root = write_lerobot(frames, tmp_path / "ds")
    a = zip_folder(root, tmp_path / "a.zip").read_bytes()
    for p in root.rglob("*.parquet"):  # touched files, same bytes
        os.utime(p, (time.time() + 100, time.time() + 100))
    assert zip_folder(root, tmp_path / "b.zip").read_bytes() == a
    with zipfile.ZipFile(tmp_path / "b.zip") as zf:
        assert all(n.startswith("ds/") for n in zf.namelist())
    flat = zip_folder(root, tmp_path / "c.zip", top=False, compress=False)
    with zipfile.ZipFile(flat) as zf:
        assert "meta/info.json" in zf.namelist()
        assert {i.compress_type for i in zf.infolist()} == {zipfile.ZIP_STORED}


def test_a_snapshot_of_links_is_refused_in_a_tar_with_the_fix_and_packs_as_a_folder(tmp_path, frames):
    """huggingface_hub's snapshot folders are symlinks into its blob cache."""
    blobs = write_lerobot(frames, tmp_path / "blobs")
    snap = tmp_path / "snapshot"
    for f in blobs.rglob("*"):
        if f.is_file():
            link = snap / f.relative_to(blobs)
            link.parent.mkdir(parents=True, exist_ok=True)
            link.symlink_to(f)
    with tarfile.open(tmp_path / "snap.tar", "w") as t:
        t.add(snap, arcname="snapshot")
    with pytest.raises(DatasetError, match="tar -h"):
        scan(tmp_path / "snap.tar", horizon=5, workdir=tmp_path)
    with tarfile.open(tmp_path / "deref.tar", "w", dereference=True) as t:  # what tar -h writes
        t.add(snap, arcname="snapshot")
    assert scan(tmp_path / "deref.tar", horizon=5, workdir=tmp_path)[0].n_frames == 75
    zipped = zip_folder(snap, tmp_path / "snap.zip")  # e4p upload's packing reads through the links
    assert scan(zipped, horizon=5, workdir=tmp_path)[0].n_frames == 75


LEROBOT_SAVED = ROOT / "tests" / "e4p" / "saved" / "lerobot"


def _lerobot_writer_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("write_with_lerobot", LEROBOT_SAVED / "write_with_lerobot.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("version", ["v3.0", "v2.1"])
def test_datasets_written_by_lerobot_itself_read_back_exactly(version, tmp_path):
    """Folders written by LeRobot's own LeRobotDataset (0.4.4 for v3.0, with a video camera and
    its data in files across two chunks; 0.3.3 for v2.1, with PNG images in the data files):
    every value as given to the writer, the tasks by LeRobot's names, the camera as info.json
    declares it. As a folder and as the zip `e4p upload` makes of it."""
    w = _lerobot_writer_module()
    folder = LEROBOT_SAVED / f"so101-{version}"
    zipped = zip_folder(folder, tmp_path / "so101.zip")
    for path in (folder, zipped):
        desc, got = scan(path, Keys("action", ("observation.state",)), horizon=20, collect=True, workdir=tmp_path)
        assert (desc.format, desc.n_episodes, desc.n_frames, desc.fps) == (f"lerobot-{version}", 3, 75, 30.0)
        want = [(e, f) for e, n in enumerate(w.LENGTHS) for f in range(n)]
        np.testing.assert_array_equal(got.actions, np.stack([w.expected_action(e, f) for e, f in want]))
        task = [w.TASKS.index(w.TASKS[e]) for e, _ in want]  # LeRobot numbers tasks as it first meets them
        np.testing.assert_array_equal(got.context, np.column_stack([np.stack([w.expected_state(e, f) for e, f in want]),
                                                                     task]))
        assert desc.tasks == [{"task_index": 0, "task": "insert the peg", "episodes": 2},
                              {"task_index": 1, "task": "insert the peg slowly", "episodes": 1}]
        assert desc.features["observation.images.wrist"] == {"dtype": "video" if version == "v3.0" else "image",
                                                              "shape": [8, 8, 3]}
        assert desc.features["action"] == {"dtype": "float32", "shape": [4]}


@pytest.mark.parametrize("version", ["v3.0", "v2.1"])
def test_a_camera_named_as_context_is_named_as_a_camera(version):
    # a project whose context_keys name the wrist camera: v3.0's video was "required column is
    # missing" (it lives under videos/), v2.1's PNG "column has type struct<bytes: binary, ...>"
    for keys in (Keys("action", ("observation.state", "observation.images.wrist")),
                 Keys("observation.images.wrist", ("observation.state",))):
        with pytest.raises(DatasetError) as e:
            scan(LEROBOT_SAVED / f"so101-{version}", keys, horizon=5)
        kind = "video" if version == "v3.0" else "image"
        assert str(e.value) == (f"'observation.images.wrist' is a camera ({kind} in meta/info.json): the action and "
                                "context are numbers from the data files; this dataset's are ['action', "
                                "'observation.state'] (file 'meta/info.json', column 'observation.images.wrist')")


def test_a_renumbered_lerobot_file_keeps_its_task_name_under_the_new_number(tmp_path, frames):
    folder = write_lerobot(frames, tmp_path / "plug", task="plug the cable", task_id=0)
    assert scan(folder, horizon=5)[0].tasks == [{"task_index": 0, "task": "plug the cable", "episodes": 3}]
    assert scan(folder, horizon=5, task_index=4)[0].tasks == [
        {"task_index": 4, "task": "plug the cable", "episodes": 3}]
    # a file without task_index takes the task given, unnamed; without one given, it shows none
    write_parquet(frames, tmp_path / "bare.parquet")
    assert scan(tmp_path / "bare.parquet", horizon=5, task_index=2)[0].tasks == [
        {"task_index": 2, "task": None, "episodes": 3}]
    assert scan(tmp_path / "bare.parquet", horizon=5)[0].tasks == []


def test_a_dataset_of_more_tasks_than_a_description_lists_says_how_many(tmp_path):
    """A language-conditioned dataset may hold an instruction per episode: the description lists
    the first LISTED_TASKS and counts them all."""
    from e4p.data.readers import LISTED_TASKS

    n = LISTED_TASKS + 7
    frames = make_frames(n_episodes=n, length=2)
    write_parquet(frames, tmp_path / "many.parquet", task_index=frames.episode)  # a task per episode
    desc = scan(tmp_path / "many.parquet", horizon=2)[0]
    assert desc.n_tasks == n and len(desc.tasks) == LISTED_TASKS
    assert desc.tasks[-1] == {"task_index": LISTED_TASKS - 1, "task": None, "episodes": 1}


def test_episode_prints_are_the_frames_whatever_file_format_batches_or_task_hold_them(tmp_path, monkeypatch):
    from e4p.data import replay_buffer

    frames = make_frames(lengths=[20, 30, 25, 40], seed=11)
    keys = Keys("action", ("observation.state",))

    def prints(path, **kw):
        return scan(path, keys, horizon=5, workdir=tmp_path, **kw)[0].episode_prints

    base = prints(write_parquet(frames, tmp_path / "a.parquet"))
    assert sorted(base) == [0, 1, 2, 3] and len(set(base.values())) == 4
    assert all(len(d) == 32 for d in base.values())
    assert "episode_prints" not in scan(tmp_path / "a.parquet", keys, horizon=5)[0].to_dict()  # stored apart
    # the same frames in every format, cut into other batches, with a task column or another task
    assert prints(write_parquet(frames, tmp_path / "groups.parquet", row_group_size=7)) == base
    assert prints(zip_folder(write_lerobot(frames, tmp_path / "v3"), tmp_path / "v3.zip")) == base
    assert prints(write_lerobot(frames, tmp_path / "v21", version="v2.1", task_id=3)) == base
    assert prints(write_lerobot(frames, tmp_path / "v21b", version="v2.1"), task_index=6) == base
    monkeypatch.setattr(replay_buffer, "BATCH_ROWS", 7)  # batches that cut episodes anywhere
    assert prints(write_zarr(frames, tmp_path / "umi.zarr.zip")) == base
    wide = pa.table({"action": pa.array(frames.actions.astype(np.float64).tolist()),  # float64 lists, as pandas
                     "observation.state": pa.array(frames.context.astype(np.float64).tolist()),
                     "episode_index": frames.episode, "frame_index": frames.frame_index})
    pq.write_table(wide, tmp_path / "pandas.parquet")
    assert prints(tmp_path / "pandas.parquet") == base
    # one value one float32 step off, anywhere inside an episode, makes that episode another recording
    actions, context = frames.actions.copy(), frames.context.copy()
    actions[20 + 17, 1] = np.nextafter(actions[20 + 17, 1], np.float32(np.inf))  # episode 1, frame 17 of 30
    context[50 + 11, 0] = np.nextafter(context[50 + 11, 0], np.float32(-np.inf))  # episode 2, frame 11 of 25
    other = prints(write_parquet(replace(frames, actions=actions, context=context), tmp_path / "b.parquet"))
    assert [e for e in base if other[e] != base[e]] == [1, 2]
    # and so does a frame less
    cut = np.flatnonzero(frames.episode == 3)[-1]
    keep = np.arange(len(frames.episode)) != cut
    shorter = Frames(frames.actions[keep], frames.context[keep], frames.episode[keep], frames.frame_index[keep])
    assert prints(write_parquet(shorter, tmp_path / "c.parquet"))[3] != base[3]


def test_an_episode_recorded_twice_in_one_file_is_refused(tmp_path):
    frames = make_frames(lengths=[20, 30, 20], seed=12)
    actions, context = frames.actions.copy(), frames.context.copy()
    actions[50:70], context[50:70] = actions[0:20], context[0:20]  # episode 2 is episode 0 again
    path = write_parquet(replace(frames, actions=actions, context=context), tmp_path / "twice.parquet")
    with pytest.raises(DatasetError, match="episode 2 holds the same frames as episode 0") as e:
        scan(path, Keys("action", ("observation.state",)), horizon=5)
    assert (e.value.column, e.value.row) == ("episode_index", 50) and "drop one of them" in str(e.value)
