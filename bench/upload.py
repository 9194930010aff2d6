"""Ingest throughput of Parquet uploads over loopback, against `cp`.

For each size: write a valid LeRobot-layout Parquet file, time `cp` of it to the
data folder's disk (and cp + fsync, since the server fsyncs), then time an
upload through the real server (streamed to disk, hashed, fsynced, validated by
a full streaming read beside the hash, renamed into the blob store) and read the server's peak
RSS (its idle RSS read after it has queued a train job, as a server in use has). Prints the
ratio cp_time / upload_time (goal ≥ 0.5) and the peak RSS
(goal < 300 MB whatever the size), and, as the ceiling of that ratio, cp_time
over the time the same client takes to POST the file to a bare uvicorn app that
drops it (`discard_app.py`). Clients: one POST by httpx and by curl, and `e4p upload`'s
resumable tus upload (e4p.client).

    .venv/bin/python bench/upload.py [--sizes-mib 100 1024] [--clients httpx curl tus] [--repeats 1] [--quick]
"""

from __future__ import annotations

import argparse
import base64
import json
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

from common import (ADMIN, Service, cpu_seconds_tree, discard_server, fmt_bytes, machine_line, peak_rss_mb,
                    server_pid)

from e4p.client import Client
from e4p.hashing import sha256_file


def write_frames(path: Path, target_bytes: int, d: int = 14, episode_len: int = 300, seed: int = 0) -> None:
    """A Parquet file of about `target_bytes`, written in row groups (never all in memory)."""
    rng = np.random.default_rng(seed)
    rows_per_group = 64 * episode_len
    writer, ep0, idx = None, 0, 0
    while writer is None or path.stat().st_size < target_bytes:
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
        writer.write_table(t)  # each call writes out one row group, so the file's size tracks it
        ep0 += n // episode_len
        idx += n
    writer.close()


def _timed(*commands: list[str]) -> float:
    t0 = time.perf_counter()
    for c in commands:
        subprocess.run(c, check=True)
    return time.perf_counter() - t0


def time_cp(src: Path, dest_dir: Path, repeats: int = 3) -> tuple[float, float]:
    """Median seconds of `cp`, and of `cp` then `sync` of the copy, into `dest_dir`.

    Each after a `sync`, so no earlier write-back is charged to it; the median,
    since a copy's time on this VM's disk varies several-fold run to run.
    """
    dest = dest_dir / "cp-copy.bin"
    plain, synced = [], []
    for _ in range(repeats):
        for times, commands in ((plain, [["cp", str(src), str(dest)]]),
                                (synced, [["cp", str(src), str(dest)], ["sync", str(dest)]])):
            subprocess.run(["sync"], check=True)
            times.append(_timed(*commands))
            dest.unlink()
    return float(np.median(plain)), float(np.median(synced))


def time_sha256(path: Path) -> tuple[str, float]:
    """The file's SHA-256 (hex) and the seconds hashing it took."""
    t0 = time.perf_counter()
    digest = sha256_file(path)
    return digest, time.perf_counter() - t0


def server_phases(log: Path) -> tuple[float | None, float]:
    """receive_s and ingest_s of the last upload, from the server's `dataset_upload` log line
    (a tus upload's has no receive_s: its bytes came in chunks, with the client's pauses between)."""
    lines = [json.loads(line) for line in log.read_text().splitlines() if '"dataset_upload"' in line]
    return lines[-1].get("receive_s"), lines[-1]["ingest_s"]


def file_chunks(path: Path, size: int = 1 << 20):
    with open(path, "rb") as f:
        while block := f.read(size):
            yield block


def _tus(url: str, data: Path, name: str, state: Path) -> tuple[int, dict]:
    """`e4p upload`'s way, resumable: e4p.client's tus upload in this process (32 MiB chunks, each
    with its checksum, CRC32C since session 43, the file's SHA-256 hashed beside them); 201 and the dataset."""
    with Client(url, ADMIN, state_dir=state) as c:
        return 201, c.upload(data, "bench", "pt", name=name, progress=False)


def _post(client: str, url: str, headers: dict, data: Path) -> tuple[int, dict]:
    """POST the file as the body with httpx (in this process) or curl (a child); status and answer."""
    if client == "httpx":
        r = httpx.post(url, headers=headers, content=file_chunks(data), timeout=600)
        return r.status_code, r.json()
    out = subprocess.run(["curl", "-sS", "-X", "POST", "-T", str(data), "-w", "\n%{http_code}",
                          *(f"-H{k}: {v}" for k, v in headers.items()), url],
                         check=True, capture_output=True, text=True).stdout
    body, _, status = out.rpartition("\n")
    return int(status), json.loads(body)


def _own_cpu() -> float:
    """CPU seconds of this process (the httpx client) and of its finished children (curl)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def run(size_mib: int, work: Path, clients: list[str], discard_url: str) -> list[dict]:
    """Upload one file of `size_mib` once per entry of `clients` into one fresh server."""
    data = work / f"frames-{size_mib}.parquet"
    write_frames(data, size_mib * 2**20)
    size = data.stat().st_size
    digest, sha_s = time_sha256(data)
    svc = Service(work / f"var-{size_mib}", E4P_MAX_UPLOAD_BYTES=4 * size)
    rows = []
    try:
        svc.start_server(workers=0)
        with svc.client() as c:
            c.post("/projects", json={"name": "bench", "action_horizon": 50})
            # the server as a deployed one is, having queued a training run: checking a train job's params
            # loaded torch into the API until session 27, 412 MB where a fresh server holds 176
            write_frames(work / "seed.parquet", 1, seed=1)  # other recordings than the file's (one row group)
            r = c.post("/projects/bench/datasets", params={"source": "pt", "name": "seed"},
                       content=(work / "seed.parquet").read_bytes())
            assert r.status_code == 201, r.text
            r = c.post("/projects/bench/jobs", json={"kind": "train", "params": {"admission": "native", "steps": 10}})
            assert r.status_code == 202, r.text
        rss_before = peak_rss_mb(server_pid(svc))
        cp_plain, cp_sync = time_cp(data, svc.data_dir)
        headers = {"Authorization": f"Bearer {ADMIN}", "Content-Type": "application/octet-stream",
                   "Content-Digest": f"sha-256=:{base64.b64encode(bytes.fromhex(digest)).decode()}:",
                   "Content-Length": str(size)}
        for n, client in enumerate(clients):
            cpu0 = cpu_seconds_tree(server_pid(svc)) + _own_cpu()
            t0 = time.perf_counter()
            if client == "tus":
                status, ds = _tus(svc.url, data, f"{client}-{n}", work / f"state-{n}")
            else:
                status, ds = _post(client, f"{svc.url}/api/v1/projects/bench/datasets?source=pt&name={client}-{n}",
                                   headers, data)
            upload = time.perf_counter() - t0
            cpu = cpu_seconds_tree(server_pid(svc)) + _own_cpu() - cpu0
            assert status == 201, ds
            receive, ingest = server_phases(svc.server.log)
            t0 = time.perf_counter()
            status, dropped = _post("httpx" if client == "tus" else client, discard_url, headers, data)
            discard = time.perf_counter() - t0
            assert status == 200 and dropped["n_bytes"] == size, dropped
            rows.append({"client": client, "size": size, "frames": ds["n_frames"], "cp": cp_plain,
                         "cp_fsync": cp_sync, "upload": upload, "discard": discard, "receive": receive, "ingest": ingest,
                         "sha256": sha_s, "cpu": cpu, "rss_idle": rss_before, "rss_peak": peak_rss_mb(server_pid(svc))})
            with svc.client() as c:  # so the next client's upload is new bytes to the server, not a dedup
                assert c.delete(f"/datasets/{ds['id']}").status_code == 204
    finally:
        svc.close()
        shutil.rmtree(work / f"var-{size_mib}", ignore_errors=True)
        data.unlink(missing_ok=True)
    return rows


def _s(seconds: float | None) -> str:
    return "-" if seconds is None else f"{seconds:.2f}"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes-mib", type=int, nargs="+", default=[100, 1024])
    ap.add_argument("--clients", nargs="+", choices=["httpx", "curl", "tus"],
                    default=["httpx", "curl", "tus"] if shutil.which("curl") else ["httpx", "tus"])
    ap.add_argument("--repeats", type=int, default=1,
                    help="upload with each client this many times in turn (into the same server)")
    ap.add_argument("--quick", action="store_true", help="one 100 MiB file")
    args = ap.parse_args()
    sizes = [100] if args.quick else args.sizes_mib
    work = Path(tempfile.mkdtemp(prefix="e4p-bench-upload-", dir=Path.cwd()))
    try:
        print(machine_line())
        print(f"{'file':>9} {'client':>6} {'cp s':>6} {'cp+sync s':>9} {'upload s':>8} {'(receive':>8} "
              f"{'ingest)':>7} {'MB/s':>5} {'cp/upload':>9} {'(cp+sync)/upload':>16} {'discard s':>9} "
              f"{'cp/discard':>10} {'sha256 s':>8} {'CPU s':>6} {'RSS idle→peak MB':>17}")
        with discard_server(work) as discard_url:
            for s in sizes:
                for r in run(s, work, args.clients * args.repeats, discard_url):
                    print(f"{fmt_bytes(r['size']):>9} {r['client']:>6} {r['cp']:>6.2f} {r['cp_fsync']:>9.2f} "
                          f"{r['upload']:>8.2f} {_s(r['receive']):>8} {r['ingest']:>7.2f} "
                          f"{r['size'] / r['upload'] / 1e6:>5.0f} {r['cp'] / r['upload']:>9.2f} "
                          f"{r['cp_fsync'] / r['upload']:>16.2f} {r['discard']:>9.2f} {r['cp'] / r['discard']:>10.2f} "
                          f"{r['sha256']:>8.2f} {r['cpu']:>6.2f} {r['rss_idle']:>8.0f} → {r['rss_peak']:<6.0f}")
        print("upload = the client's POST: receive (stream to disk, the SHA-256 following in a thread) then ingest (the\n"
              "rest of the SHA-256 beside the full validating read and an fsync, rename), as the server logs them; cp and cp+sync are medians of 3; discard s is\n"
              "the same client's POST of the same file to a bare uvicorn app that drops the body (bench/discard_app.py):\n"
              "cp/discard bounds cp/upload for any server on uvicorn here; sha256 s is hashlib alone on the file, a\n"
              "floor the contract's digest puts under any upload; CPU s is the server's and the client's CPU time during\n"
              "the upload: on 2 cores no schedule finishes in under half of it. tus is e4p.client's resumable\n"
              "upload (what `e4p upload` does): 32 MiB PATCHes, the file's SHA-256 hashed beside them, its ingest the last one's\n"
              "validation; its discard is httpx's POST.\n"
              "goal cp/upload ≥ 0.5, peak RSS < 300 MB independent of size (the peak is the server's since it started)")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
