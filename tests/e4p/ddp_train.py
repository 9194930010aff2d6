"""Run by torchrun in tests: data-parallel training on CPU (gloo), or on GPUs (nccl); rank 0 writes
the loss curve and the device each rank trained on."""

import json
import sys

import numpy as np
import torch.distributed as dist

from e4p.admission import AdmissionWindows
from e4p.data import Chunks
from e4p.train import TrainConfig, train_policy
from worker.ddp_train import leave


def task(seed=0, n_ep=40, per=20, H=4, d=2, k=3):
    rng = np.random.default_rng(seed)
    c = np.repeat(rng.normal(size=(n_ep, k)), per, 0)
    W = np.random.default_rng(99).normal(size=(H * d, k)) * 0.5
    a = c @ W.T + 0.05 * rng.normal(size=(len(c), H * d))
    return Chunks.from_arrays(a.reshape(-1, H, d), c, np.repeat(np.arange(n_ep), per))


def main(out: str, mode: str) -> None:
    distributed = mode in ("ddp", "nccl")
    if distributed:
        dist.init_process_group("nccl" if mode == "nccl" else "gloo")
    res = train_policy({"pt": task(0), "pm": task(1)}, AdmissionWindows.e4p(t_pm=0.5, sources=["pt", "pm"]),
                       config=TrainConfig(steps=300, batch_size=128, log_every=10, seed=0))
    device = str(next(res.policy.parameters()).device)
    devices = [device]
    if distributed:
        devices = [None] * dist.get_world_size()
        dist.all_gather_object(devices, device)
    if not distributed or dist.get_rank() == 0:
        json.dump({"losses": res.losses, "hist": res.t_histograms, "devices": devices}, open(out, "w"))
    if distributed:
        dist.barrier()  # leave together and without the process group's teardown, as worker/ddp_train.py does
        leave()


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
