"""`train`: an admission-controlled training run, streamed into the database.

The run row is keyed by the job id, so a job re-claimed after a crash finds
its run, drops the metrics logged after the last checkpoint, and resumes from
that checkpoint: one continuous loss curve.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from sqlalchemy import delete, select

from app.db import db_now
from app.models import Run, RunMetric
from app.storage import BlobStore, run_folder
from e4p.hashing import sha256_file as file_sha256
from e4p.policy import FlowPolicy

from ..context import Stop
from ..runner import THREAD_VARS, JobFailed
from ..training import checkpoint_step, execute, summary
from .common import dataset_files, load_project


def ensure_run(ctx, project, params: dict, purpose: str) -> int:
    with ctx.db.write() as s:
        run = s.scalars(select(Run).where(Run.job_id == ctx.job_id)).first()
        if run is None:
            run = Run(project_id=project.id, job_id=ctx.job_id, purpose=purpose, admission=params["admission"],
                      windows=params["windows"], boundary_ids=params.get("boundary_ids", {}),
                      dataset_ids=params["datasets"], config={k: v for k, v in params.items() if k != "datasets"})
            s.add(run)
            s.flush()
        run.status = "running"
        return run.id


def _spec(ctx, project, params: dict, run_dir: Path) -> dict:
    files = {src: dataset_files(ctx, ids) for src, ids in params["datasets"].items()}
    return {"paths": {src: f[0] for src, f in files.items()}, "task_index": {src: f[1] for src, f in files.items()},
            "action_key": project.action_key, "context_keys": list(project.context_keys),
            "horizon": project.action_horizon, "windows": params["windows"],
            "source_weights": params.get("source_weights"), "loss_weights": params.get("loss_weights"),
            **{k: params[k] for k in ("steps", "batch_size", "lr", "seed", "time_law", "val_fraction",
                                      "checkpoint_every", "log_every")},
            "checkpoint": str(run_dir / "train.ckpt"), "workdir": str(ctx.scratch),
            "events": str(run_dir / "events.jsonl"), "stop_file": str(run_dir / "STOP"),
            "policy_out": str(run_dir / "policy.safetensors"), "result_out": str(run_dir / "result.json")}


@contextmanager
def _attempt_lock(ctx, run_dir: Path, progress: float, timeout: float = 300.0):
    """Hold the run folder's lock for a whole attempt; yields the open lock file.

    A torchrun started by an earlier attempt whose job process died (killed, out
    of memory) inherited this lock and keeps it until its ranks notice their
    owner is gone and stop, after saving a checkpoint. The retry waits for that
    before it reads the checkpoint, or two attempts would train one run."""
    with open(run_dir / "attempt.lock", "a") as f:
        deadline = time.monotonic() + timeout
        while True:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"an earlier attempt's torchrun still holds {run_dir / 'attempt.lock'} after "
                                       f"{timeout:.0f} s; stop its processes (torchrun.log names them)") from None
                ctx.check()
                ctx.progress(progress, "waiting for an earlier attempt's torchrun to stop")
                time.sleep(0.5)
        yield f


def train_run(ctx, project, run_id: int, params: dict, lo: float = 0.0, hi: float = 1.0) -> tuple[FlowPolicy, dict]:
    """Train (or resume) run `run_id`; returns the EMA policy and a summary. Raises Stop when stopped."""
    run_dir = run_folder(ctx.settings, run_id)
    run_dir.mkdir(parents=True, exist_ok=True)
    with _attempt_lock(ctx, run_dir, lo) as lock:
        spec = _spec(ctx, project, params, run_dir)
        resumed = checkpoint_step(spec["checkpoint"])
        with ctx.db.write() as s:  # metrics after the checkpoint will be logged again
            s.execute(delete(RunMetric).where(RunMetric.run_id == run_id, RunMetric.step > resumed))

        def on_event(e: dict) -> None:
            with ctx.db.write() as s:
                logged = select(RunMetric.id).where(RunMetric.run_id == run_id, RunMetric.step == e["step"])
                if s.scalars(logged).first() is None:
                    s.add(RunMetric(run_id=run_id, step=e["step"], loss=e["loss"], val_loss=e.get("val_loss"),
                                    lr=e.get("lr")))
                s.get(Run, run_id).step = e["step"]
            # the run named: a list of train jobs read alike, each "step 500/500, loss 0.17"
            ctx.progress(lo + (hi - lo) * e["step"] / e["steps"],
                         f"run {run_id}: step {e['step']}/{e['steps']}, loss {e['loss']:.4f}"
                         + (f", val {e['val_loss']:.4f}" if e.get("val_loss") is not None else ""))

        # an earlier attempt's torchrun trained on after its job process died, up to the checkpoint
        # it saved on stopping: its rank 0 logged those steps, which nobody read into the database
        for e in _read_events(Path(spec["events"])):
            if e["step"] <= resumed:
                on_event(e)
        if resumed:
            ctx.progress(lo + (hi - lo) * resumed / params["steps"], f"run {run_id}: resuming from step {resumed}")
        if params.get("nproc", 1) > 1:
            policy, result = _torchrun(ctx, spec, params["nproc"], on_event, lock)
        else:
            res = execute(spec, callback=on_event, should_stop=lambda: ctx.stopping)
            policy, result = res.policy, summary(res)
            policy.save(spec["policy_out"])
        sha = file_sha256(Path(spec["policy_out"]))
        size = Path(spec["policy_out"]).stat().st_size
        BlobStore(ctx.settings).commit(Path(spec["policy_out"]), sha)
        with ctx.db.write() as s:
            run = s.get(Run, run_id)
            run.pi, run.loss_weights, run.windows = result["pi"], result["loss_weights"], result["windows"]
            run.t_histograms, run.t_ranges, run.step = result["t_histograms"], result["t_ranges"], result["step"]
            run.checkpoint_sha256, run.checkpoint_size = sha, size  # a stopped run keeps its last weights
            run.status = "stopped" if result["stopped"] else "succeeded"
            run.finished_at = db_now(s)
        if result["stopped"]:
            raise Stop()
        return policy, {**result, "run_id": run_id, "checkpoint_sha256": sha}


def _read_events(path: Path, start: int = 0) -> list[dict]:
    """The metric events rank 0 has appended so far, from line `start` on; a last line
    still being written is left for later."""
    if not path.exists():
        return []
    text = path.read_text()
    return [json.loads(line) for line in text[:text.rfind("\n") + 1].splitlines()[start:]]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ranks_fit(nproc: int) -> None:
    """torchrun's ranks fit this worker: a GPU each, or without one a CPU each. Each rank is a
    process holding the whole of the run's data: nproc=64 on this 2-CPU machine ran 64 of them, on
    17 GB of its 24, each at a 64th of the speed."""
    import torch

    if torch.cuda.is_available():
        have, what = torch.cuda.device_count(), "GPU(s): one rank a GPU"
    else:
        from joblib import cpu_count  # a container's CPU limit counts

        have, what = cpu_count(), "CPU(s) and no GPU: each rank is a process holding the whole dataset"
    if nproc > have:
        raise JobFailed(f"nproc {nproc} asks for more ranks than this worker's {have} {what}; give nproc "
                        f"{have} or less (or run the job on a worker with more)")


def _torchrun(ctx, spec: dict, nproc: int, on_event, lock) -> tuple[FlowPolicy, dict]:
    _ranks_fit(nproc)
    run_dir = Path(spec["checkpoint"]).parent
    for name in ("events", "stop_file", "result_out"):
        Path(spec[name]).unlink(missing_ok=True)
    spec_path = run_dir / "spec.json"
    # the ranks stop if this process dies; torchrun holds the attempt lock until they have
    spec_path.write_text(json.dumps({**spec, "owner_pid": os.getpid()}))
    # the job's CPU threads (worker.runner.job_threads) shared among its ranks
    omp = os.environ.get("OMP_NUM_THREADS", "")
    per_rank = str(max(1, (int(omp) if omp.isdigit() else 1) // nproc))
    env = {**os.environ, **{v: per_rank for v in THREAD_VARS}}
    log = open(run_dir / "torchrun.log", "ab")
    proc = subprocess.Popen([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", str(nproc),
                             "--master_addr", "127.0.0.1", "--master_port", str(_free_port()),
                             "-m", "worker.ddp_train", str(spec_path)], env=env, stdout=log, stderr=subprocess.STDOUT,
                            pass_fds=(lock.fileno(),))
    seen = 0

    def drain() -> None:
        nonlocal seen
        events = _read_events(Path(spec["events"]), seen)
        for e in events:
            on_event(e)
        seen += len(events)

    while proc.poll() is None:
        if ctx.stopping:
            Path(spec["stop_file"]).touch()
        drain()
        time.sleep(0.5)
    drain()
    log.close()
    if proc.returncode != 0:
        failed = Path(spec["result_out"])
        if failed.exists() and "error" in (said := json.loads(failed.read_text())):
            raise JobFailed(said["error"])
        tail = (run_dir / "torchrun.log").read_text(errors="replace")[-3000:]
        raise RuntimeError(f"torchrun exited with {proc.returncode}:\n{tail}")
    return FlowPolicy.load(spec["policy_out"]), json.loads(Path(spec["result_out"]).read_text())


def run(ctx) -> dict:
    project = load_project(ctx)
    run_id = ensure_run(ctx, project, ctx.params, "train")
    _, result = train_run(ctx, project, run_id, ctx.params)
    return result
