"""Ingest throughput of one-shot Parquet uploads over loopback, against `cp`.

For each size: write a valid LeRobot-layout Parquet file, time `cp` of it to the
data folder's disk (and cp + fsync, since the server fsyncs), then time an
upload through the real server (streamed to disk, hashed, fsynced, validated by
a full streaming read, renamed into the blob store) and read the server's peak
RSS. Prints the ratio cp_time / upload_time (goal ≥ 0.5) and the peak RSS
(goal < 300 MB whatever the size).

    .venv/bin/python bench/upload.py [--sizes-mib 100 1024] [--quick]
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from common import ADMIN, Service, fmt_bytes, peak_rss_mb, server_pid

ROW_BYTES = 14 * 4 + 14 * 4 + 3 * 8 + 4  # action, state, three int64 indices, timestamp


def write_frames(path: Path, target_bytes: int, d: int = 14, episode_len: int = 300) -> None:
    """A Parquet file of about `target_bytes`, written in row groups (never all in memory)."""
    rng = np.random.default_rng(0)
    rows_per_group = 64 * episode_len
    writer, written, ep0, idx = None, 0, 0, 0
    while written < target_bytes:
        n = rows_per_group
        act = rng.standard_normal((n, d), dtype=np.float32)
        ctx = rng.standard_normal((n, d), dtype=np.float32)
        ep = ep0 + np.arange(n) // episode_len
        fr = np.arange(n) % episode_len
        t = pa.table({
            "action": pa.FixedSizeListArray.from_arrays(pa.array(act.ravel()), d),
            "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(ctx.ravel()), d),
            "timestamp": pa.array((fr / 30).astype(np.float32)),
            "frame_index": pa.array(fr.astype(np.int64)),
            "episode_index": pa.array(ep.astype(np.int64)),
            "index": pa.array(np.arange(idx, idx + n, dtype=np.int64)),
        })
        if writer is None:
            writer = pq.ParquetWriter(path, t.schema, compression="none")
        writer.write_table(t)
        written += n * ROW_BYTES
        ep0 += n // episode_len
        idx += n
    writer.close()


def time_cp(src: Path, dest_dir: Path) -> tuple[float, float]:
    dest = dest_dir / "cp-copy.bin"
    subprocess.run(["sync"], check=True)
    t0 = time.perf_counter()
    subprocess.run(["cp", str(src), str(dest)], check=True)
    plain = time.perf_counter() - t0
    dest.unlink()
    subprocess.run(["sync"], check=True)
    t0 = time.perf_counter()
    subprocess.run(["cp", str(src), str(dest)], check=True)
    fd = os.open(dest, os.O_RDONLY)
    os.fsync(fd)
    os.close(fd)
    synced = time.perf_counter() - t0
    dest.unlink()
    return plain, synced


def file_chunks(path: Path, size: int = 1 << 20):
    with open(path, "rb") as f:
        while block := f.read(size):
            yield block


def run(size_mib: int, work: Path) -> dict:
    data = work / f"frames-{size_mib}.parquet"
    write_frames(data, size_mib * 2**20)
    size = data.stat().st_size
    digest = hashlib.sha256()
    for b in file_chunks(data):
        digest.update(b)
    svc = Service(work / f"var-{size_mib}", E4P_MAX_UPLOAD_BYTES=4 * size)
    try:
        svc.start_server(workers=0)
        with svc.client() as c:
            c.post("/projects", json={"name": "bench", "action_horizon": 50})
        rss_before = peak_rss_mb(server_pid(svc))
        cp_plain, cp_sync = time_cp(data, svc.data_dir)
        headers = {"Authorization": f"Bearer {ADMIN}",
                   "Content-Digest": f"sha-256=:{base64.b64encode(digest.digest()).decode()}:",
                   "Content-Length": str(size)}
        t0 = time.perf_counter()
        r = httpx.post(f"{svc.url}/api/v1/projects/bench/datasets?source=pt&name=bench", headers=headers,
                       content=file_chunks(data), timeout=600)
        upload = time.perf_counter() - t0
        assert r.status_code == 201, r.text
        peak = peak_rss_mb(server_pid(svc))
    finally:
        svc.close()
        shutil.rmtree(work / f"var-{size_mib}", ignore_errors=True)
        data.unlink(missing_ok=True)
    return {"size": size, "frames": r.json()["n_frames"], "cp": cp_plain, "cp_fsync": cp_sync, "upload": upload,
            "rss_idle": rss_before, "rss_peak": peak}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes-mib", type=int, nargs="+", default=[100, 1024])
    ap.add_argument("--quick", action="store_true", help="one 100 MiB file")
    args = ap.parse_args()
    sizes = [100] if args.quick else args.sizes_mib
    work = Path(tempfile.mkdtemp(prefix="e4p-bench-upload-", dir=Path.cwd()))
    try:
        print(f"{'file':>9} {'frames':>10} {'cp s':>7} {'cp+fsync s':>10} {'upload s':>9} {'MB/s':>7} "
              f"{'cp/upload':>9} {'(cp+fsync)/upload':>17} {'server RSS idle→peak MB':>24}")
        for s in sizes:
            r = run(s, work)
            print(f"{fmt_bytes(r['size']):>9} {r['frames']:>10} {r['cp']:>7.2f} {r['cp_fsync']:>10.2f} "
                  f"{r['upload']:>9.2f} {r['size'] / r['upload'] / 1e6:>7.0f} {r['cp'] / r['upload']:>9.2f} "
                  f"{r['cp_fsync'] / r['upload']:>17.2f} {r['rss_idle']:>11.0f} → {r['rss_peak']:<8.0f}")
        print("upload = stream to disk + SHA-256 + fsync + full validating read + rename; goal cp/upload ≥ 0.5, "
              "peak RSS < 300 MB independent of size")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
