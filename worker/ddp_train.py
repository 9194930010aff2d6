"""Entry point of each `torchrun` rank of a data-parallel `train` job.

    python -m torch.distributed.run --nproc_per_node N -m worker.ddp_train SPEC.json

Rank 0 appends metric events to the spec's events file (the worker tails it
into the database) and writes the policy and a result summary; every rank
stops when the spec's stop file appears (cancel or shutdown) or when the job
process that started it has died (its retry will train the run again).
"""

from __future__ import annotations

import json
import os
import sys

import torch
import torch.distributed as dist

from e4p.train import local_gpu

from .processes import gone
from .training import execute, summary, write_json


def main(spec_path: str) -> None:
    spec = json.load(open(spec_path))
    if torch.cuda.is_available():
        local_gpu()  # this rank's own, current before NCCL starts
    dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    rank = dist.get_rank()
    events = open(spec["events"], "a") if rank == 0 else None

    def callback(event: dict) -> None:
        events.write(json.dumps(event) + "\n")
        events.flush()

    try:
        res = execute(spec, callback=callback if rank == 0 else None,
                      should_stop=lambda: os.path.exists(spec["stop_file"]) or gone(spec.get("owner_pid")))
    except ValueError as e:  # e4p's word for input it cannot train on (a diverged loss): the job fails
        # at once rather than being retried, as it does in one process. Every rank raises at the
        # same step (the loss is their mean), so none is left waiting in a collective.
        if rank == 0:
            write_json(spec["result_out"], {"error": f"{type(e).__name__}: {e}"})
        leave(1)
    if rank == 0:
        res.policy.save(spec["policy_out"])
        write_json(spec["result_out"], summary(res))
        events.close()
    # every rank leaves together: a rank tearing gloo down while rank 0 is still saving
    # sometimes aborted (SIGABRT, "terminate called without an active exception"), failing the run
    dist.barrier()
    leave()


def leave(code: int = 0) -> None:
    """Exit without tearing the process group down. After the barrier, rank 0 of a test run still
    aborted once in its teardown ("terminate called without an active exception": a gloo thread
    destroyed while joinable); nothing is left to do that needs it, and the kernel closes its sockets."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    main(sys.argv[1])
