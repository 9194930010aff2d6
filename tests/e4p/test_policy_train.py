import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from e4p.admission import AdmissionWindows
from e4p.data import Chunks
from e4p.policy import FlowPolicy, PolicyConfig, callable_velocity, export_velocity, load_exported_velocity
from e4p.reliance import diagnose_tm
from e4p.train import Diverged, TrainConfig, action_error, train_policy

from ..helpers import ROOT, free_port, gaussian_chunks
from .ddp_train import task


def small_config(**kw):
    return TrainConfig(**{"steps": 200, "batch_size": 64, "log_every": 20, "val_every": 100, **kw})


def test_policy_save_load_and_export_give_the_same_velocity(tmp_path):
    torch.manual_seed(0)
    p = FlowPolicy(PolicyConfig(horizon=4, action_dim=2, context_dim=3, hidden=32, depth=2)).eval()
    x, c, t = torch.randn(5, 4, 2), torch.randn(5, 3), torch.rand(5)
    q = FlowPolicy.load(p.save(tmp_path / "p.safetensors"))
    torch.testing.assert_close(q.velocity(x, c, t), p.velocity(x, c, t))
    ex = load_exported_velocity(export_velocity(p, tmp_path / "v.pt2"))
    torch.testing.assert_close(ex(x, c, t), p.velocity(x, c, t), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ex(torch.randn(9, 4, 2), torch.randn(9, 3), torch.rand(9)).shape, torch.Size([9, 4, 2]))
    with pytest.raises(ValueError, match="not an e4p policy"):
        (tmp_path / "junk.safetensors").write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{}      ")
        FlowPolicy.load(tmp_path / "junk.safetensors")
    # a download cut short, a torch.save file: safetensors' own error alone ("header too small")
    whole = (tmp_path / "p.safetensors").read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(whole[:len(whole) // 2])
    torch.save(p.state_dict(), tmp_path / "torch.pt")
    for bad in ("cut.safetensors", "torch.pt"):
        with pytest.raises(ValueError, match=f"{bad} is not a whole safetensors file .*`e4p runs checkpoint`"):
            FlowPolicy.load(tmp_path / bad)


def test_sample_takes_one_context_or_a_batch_and_names_the_width_it_needs():
    """A lab's robot loop holds one observation: [k] gives one chunk [H, d], [B, k] a batch; a
    context of the wrong width (the task index left off) says what the policy takes, where it
    was a matmul's shape error."""
    torch.manual_seed(0)
    p = FlowPolicy(PolicyConfig(horizon=4, action_dim=2, context_dim=3, hidden=32, depth=2)).eval()
    batch = p.sample(np.array([[0.1, 0.2, 0.0], [0.3, 0.1, 0.0]]), seed=4)
    assert batch.shape == (2, 4, 2)
    np.testing.assert_allclose(p.sample([0.1, 0.2, 0.0], seed=4), p.sample(torch.tensor([[0.1, 0.2, 0.0]]), seed=4)[0])
    for bad, shape in ((np.zeros((1, 2)), r"\[2\]"), (np.zeros(4), r"\[4\]"), (np.zeros((1, 3, 1)), r"\[3, 1\]")):
        with pytest.raises(ValueError, match=shape + " per example; this policy takes 3 values"):
            p.sample(bad)
    # a sensor's NaN in the robot loop: a chunk of NaN commands came back
    with pytest.raises(ValueError, match="context holds NaN or infinite values"):
        p.sample([0.1, float("nan"), 0.0])
    with pytest.raises(ValueError, match="context 1 holds NaN or infinite values"):
        p.sample(np.array([[0.1, 0.2, 0.0], [0.3, np.inf, 0.0]]))
    # steps=-1 returned the starting noise as the robot's actions; 0 divided by zero
    for steps in (-1, 0, 2.5, True):
        with pytest.raises(ValueError, match=f"steps must be a whole number of Euler steps, at least 1.*got {steps}"):
            p.sample([0.1, 0.2, 0.0], steps=steps)
    assert p.sample(np.zeros((0, 3))).shape == (0, 4, 2)  # an empty batch: none, not a reshape error


def test_a_program_exported_with_a_fixed_batch_probes_as_a_dynamic_one(tmp_path):
    """torch.export's default fixes the batch at the example's size: a lab's π0.5 exported so
    failed in diagnose_tm with "Guard failed: x.size()[0] == 8". Its batches are cut to that size
    now, and the inputs cast to the program's dtypes (a bf16 export took float32 as an error)."""
    torch.manual_seed(0)
    p = FlowPolicy(PolicyConfig(horizon=4, action_dim=2, context_dim=3, hidden=32, depth=2)).eval()

    class Bf16(torch.nn.Module):  # a policy served in bfloat16: its inputs and output in bf16
        def __init__(self, policy):
            super().__init__()
            self.p = policy

        def forward(self, x, c, t):
            return self.p.velocity(x.float(), c.float(), t.float()).to(torch.bfloat16)

    fixed = tmp_path / "fixed.pt2"
    torch.export.save(torch.export.export(Bf16(p).eval(), (torch.zeros(8, 4, 2, dtype=torch.bfloat16),
                                                           torch.zeros(8, 3, dtype=torch.bfloat16),
                                                           torch.zeros(8, dtype=torch.bfloat16))), str(fixed))
    ex, dyn = load_exported_velocity(fixed), load_exported_velocity(export_velocity(p, tmp_path / "dyn.pt2"))
    for n in (0, 5, 8, 19):  # fewer than the program's batch, as many, and more with a remainder
        x, c, t = torch.randn(n, 4, 2), torch.randn(n, 3), torch.rand(n)
        want = Bf16(p)(x.bfloat16(), c.bfloat16(), t.bfloat16()).float()
        got = ex(x, c, t)
        assert got.dtype == torch.float32 and got.shape == (n, 4, 2)
        torch.testing.assert_close(got, want)
    chunks = task()
    r = [diagnose_tm(v, chunks, n_chunks=64, n_partner_maps=2, n_flow_times=6, n_bootstrap=20) for v in (ex, dyn)]
    np.testing.assert_allclose(r[0].d_act, r[1].d_act, rtol=0.05)  # bf16 against float32
    with pytest.raises(ValueError, match=r"takes x_t of shape \[B, 4, 2\], got \[3, 5, 2\]"):
        ex(torch.randn(3, 5, 2), torch.randn(3, 3), torch.rand(3))


def test_a_policy_whose_context_is_no_vector_is_probed_through_row_numbers():
    """A VLA's context is images, a prompt and the robot's state, not the [B, k] vector diagnose_tm
    swaps between episodes. Each chunk's row number as its context, and the callable looking the
    observation up, give the curves the observation itself gives: to the last digit."""
    torch.manual_seed(0)
    p = FlowPolicy(PolicyConfig(horizon=4, action_dim=2, context_dim=3, hidden=32, depth=2)).eval()
    chunks = task()
    observations = torch.from_numpy(chunks.context)  # stands for the lab's own records, looked up by row
    rows = Chunks.from_arrays(chunks.actions, np.arange(len(chunks)), chunks.episode)

    def looked_up(x, row, t):
        return p.velocity(x, observations[row[:, 0].long()], t)

    kw = dict(n_chunks=64, n_partner_maps=2, n_flow_times=6, n_bootstrap=20)
    direct, by_row = diagnose_tm(p.velocity, chunks, **kw), diagnose_tm(callable_velocity(looked_up), rows, **kw)
    np.testing.assert_array_equal(by_row.d_act, direct.d_act)
    np.testing.assert_array_equal(by_row.d_ctx, direct.d_ctx)
    assert by_row.t_tm == direct.t_tm


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_a_policy_trained_on_a_gpu_is_probed_from_the_cpu_chunks_diagnose_tm_reads(tmp_path):
    # train_policy leaves its policy on the GPU, and diagnose_tm's batches are on the CPU (device=None):
    # the README's library tour, and every diagnose_tm job of a GPU worker, stopped at "Expected all
    # tensors to be on the same device"
    res = train_policy({"pt": task()}, AdmissionWindows.native(["pt"]), config=small_config(steps=50))
    assert next(res.policy.parameters()).device.type == "cuda"
    kw = dict(n_chunks=64, n_partner_maps=2, n_flow_times=6, n_bootstrap=20)
    on_gpu = diagnose_tm(res.policy.velocity, task(), **kw)
    on_cpu = diagnose_tm(FlowPolicy.load(res.policy.save(tmp_path / "p.safetensors")).velocity, task(), **kw)
    np.testing.assert_allclose(on_gpu.d_act, on_cpu.d_act, rtol=1e-4)
    np.testing.assert_allclose(on_gpu.d_ctx, on_cpu.d_ctx, rtol=1e-4)


def test_probe_runs_on_every_adapter_alike(tmp_path):
    torch.manual_seed(0)
    p = FlowPolicy(PolicyConfig(horizon=4, action_dim=2, context_dim=3, hidden=32, depth=2)).eval()
    chunks = task()
    ex = load_exported_velocity(export_velocity(p, tmp_path / "v.pt2"))
    numpy_fn = callable_velocity(lambda x, c, t: p.velocity(torch.from_numpy(x), torch.from_numpy(c),
                                                            torch.from_numpy(t)).detach().numpy(), numpy=True)
    r = [diagnose_tm(v, chunks, n_chunks=64, n_partner_maps=2, n_flow_times=6, n_bootstrap=20)
         for v in (p.velocity, ex, numpy_fn)]
    np.testing.assert_allclose(r[0].d_act, r[1].d_act, rtol=1e-4)
    np.testing.assert_allclose(r[0].d_act, r[2].d_act, rtol=1e-4)


def test_training_learns_and_is_deterministic():
    pt, val = task(0), task(5, n_ep=10)
    cfg = small_config(steps=400)
    a = train_policy({"pt": pt}, AdmissionWindows.native(["pt"]), config=cfg, val=val)
    b = train_policy({"pt": pt}, AdmissionWindows.native(["pt"]), config=cfg, val=val)
    assert a.losses == b.losses
    assert a.val_losses[-1][1] < 0.5 * a.val_losses[0][1]
    err = action_error(a.policy, val)
    baseline = float(((val.actions - pt.actions.mean(0)) ** 2).mean())  # predicting the mean chunk
    assert err["action_mse"] < 0.5 * baseline


def test_windows_and_loss_weights_are_honoured():
    said = []
    res = train_policy({"pt": task(0), "pm": task(1), "tm": task(2)}, AdmissionWindows.e4p(0.6, 0.3),
                       config=small_config(hist_bins=10), source_weights={"pt": 2, "pm": 1, "tm": 1},
                       loss_weights={"pm": 0.5}, progress=lambda f, m: said.append((f, m)))
    # each logged step (every 20 of 200), as a bar (progress=True) draws it
    assert [f for f, _ in said] == [k / 10 for k in range(1, 11)]
    assert said[-1][1] == f"step 200/200, loss {res.losses[-1][1]:.4g}"
    h = {s: np.array(v) for s, v in res.t_histograms.items()}
    assert h["pm"][:6].sum() == 0 and h["pm"][6:].min() > 0  # pm only in [0.6, 1]
    assert h["tm"][3:].sum() == 0 and h["tm"][:3].min() > 0  # tm only in [0, 0.3]
    assert h["pt"].min() > 0
    total = sum(v.sum() for v in h.values())
    assert abs(h["pt"].sum() / total - 0.5) < 0.03  # π as given
    assert res.pi == {"pt": 0.5, "pm": 0.25, "tm": 0.25} and res.loss_weights["pm"] == 0.5
    # what a notebook shows of it: not the module and every logged loss
    assert repr(res) == (f"TrainResult(step 200, last loss {res.losses[-1][1]:.4g}, windows pt [0, 1], pm [0.6, 1], "
                         "tm [0, 0.3], pi pt 0.5, pm 0.25, tm 0.25)")


def test_another_tasks_index_does_not_blow_up_training():
    # LeRobot data: pt's context ends in task_index 0 throughout, tm's in 1. Normalised with pt's
    # statistics, that 1 was divided by a zero std (1e6 as an input) and the loss went to thousands.
    def with_task(chunks, index):
        return Chunks.from_arrays(chunks.actions, np.column_stack([chunks.context, np.full(len(chunks), index)]),
                                  chunks.episode)

    pt, tm = with_task(task(0), 0), with_task(task(2), 1)
    res = train_policy({"pt": pt, "tm": tm}, AdmissionWindows.native(["pt", "tm"]), config=small_config())
    assert np.abs(res.policy.context_normalizer.normalize(tm.context)).max() < 10
    alone = train_policy({"pt": pt}, AdmissionWindows.native(["pt"]), config=small_config())
    peak = lambda r: max(loss for _, loss in r.losses)  # noqa: E731
    assert peak(res) < 2 * peak(alone)  # the first steps' loss is no larger than pt's alone


def test_a_diverging_run_stops_at_its_first_non_finite_loss_and_says_why():
    """pm recorded at 1e20 the scale of pt (normalised by pt's statistics) overflows float32 in
    the loss: training went on with NaN weights to the end, and the service could not store its
    NaN loss (a NOT NULL column), so the job ran three times and failed with an IntegrityError."""
    pm = task(1)
    huge = Chunks.from_arrays(pm.actions * 1e20, pm.context, pm.episode)
    events = []
    with pytest.raises(Diverged, match=r"the training loss is (nan|inf) at step 20 of 200: the run diverged"):
        train_policy({"pt": task(0), "pm": huge}, AdmissionWindows.native(["pt", "pm"]), config=small_config(),
                     callback=events.append)
    assert events == []  # the first log step found it; nothing non-finite was reported as a loss
    assert issubclass(Diverged, ValueError)  # the worker fails a ValueError at once, without retrying


def test_resume_from_checkpoint_continues_the_same_curve(tmp_path):
    srcs, w = {"pt": task(0)}, AdmissionWindows.native(["pt"])
    cfg = small_config(steps=200, checkpoint_every=50)
    full = train_policy(srcs, w, config=cfg)
    calls = {"n": 0}

    def stop_after_120():
        calls["n"] += 1
        return calls["n"] > 120

    ck = tmp_path / "train.ckpt"
    said = []
    part = train_policy(srcs, w, config=cfg, checkpoint=ck, should_stop=stop_after_120,
                        progress=lambda f, m: said.append((f, m)))
    assert part.stopped and part.step == 120 and ck.exists()
    assert said[-1] == (0.6, "stopped at step 120/200")  # not the last logged step's "step 100/200"
    rest = train_policy(srcs, w, config=cfg, checkpoint=ck)
    assert rest.step == 200 and not rest.stopped
    assert [s for s, _ in rest.losses] == [s for s, _ in full.losses]
    np.testing.assert_allclose([l for _, l in rest.losses], [l for _, l in full.losses], rtol=1e-5)


def test_the_ema_averages_the_trained_weights_alone(tmp_path):
    # bias-corrected: after step 1 the EMA is that step's weights, after step 2 the weights of
    # steps 1 and 2 in the ratio decay : 1. Started from the initial weights it kept decay^step of
    # them: 0.995 after one step, a fifth of a 300-step run's policy
    srcs, w = {"pt": task(0)}, AdmissionWindows.native(["pt"])
    beta = 0.9
    ck = tmp_path / "train.ckpt"
    train_policy(srcs, w, config=small_config(steps=1, ema_decay=beta, warmup=0, lr=1e-2), checkpoint=ck)
    one = torch.load(ck, weights_only=False)
    for name, p in one["model"].items():
        torch.testing.assert_close(one["ema"][name], p)
    train_policy(srcs, w, config=small_config(steps=2, ema_decay=beta, warmup=0, lr=1e-2), checkpoint=ck)
    two = torch.load(ck, weights_only=False)
    assert two["step"] == 2
    for name, p in two["model"].items():
        torch.testing.assert_close(two["ema"][name], (beta * one["model"][name] + p) / (1 + beta), rtol=0, atol=1e-6)
    # the steps moved the weights far beyond that tolerance, so the checks tell the averages apart
    assert (two["model"]["denoiser.0.weight"] - one["model"]["denoiser.0.weight"]).abs().max() > 1e-3


def test_torchrun_two_cpu_processes_match_one(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    script = str(ROOT / "tests/e4p/ddp_train.py")
    subprocess.run([sys.executable, script, str(tmp_path / "one.json"), "single"], check=True, env=env, timeout=300)
    # a port the OS says is free (one derived from the pid was sometimes taken, and the run failed)
    ddp = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port",
                          str(free_port()), script, str(tmp_path / "two.json"), "ddp"],
                         env=env, timeout=300, capture_output=True, text=True)
    assert ddp.returncode == 0, ddp.stdout[-2000:] + ddp.stderr[-4000:]
    one = np.array([l for _, l in json.load(open(tmp_path / "one.json"))["losses"]])
    two_run = json.load(open(tmp_path / "two.json"))
    two = np.array([l for _, l in two_run["losses"]])
    assert len(one) == len(two)
    assert np.corrcoef(np.log(one), np.log(two))[0, 1] > 0.9
    assert abs(np.log(two[-5:].mean() / one[-5:].mean())) < 0.3
    # both ranks' samples are counted: the global batch matches one process
    assert sum(map(sum, two_run["hist"].values())) == 300 * 128
    assert two_run["devices"] == ["cpu", "cpu"]


@pytest.mark.skipif(not torch.cuda.is_available() or torch.cuda.device_count() < 2, reason="needs two CUDA devices")
def test_torchrun_on_two_gpus_trains_each_rank_on_its_own(tmp_path):
    # "cuda" alone put both ranks on cuda:0, which NCCL refuses ("Duplicate GPU detected")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "CUDA_VISIBLE_DEVICES": "0,1"}
    ddp = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port",
                          str(free_port()), str(ROOT / "tests/e4p/ddp_train.py"), str(tmp_path / "two.json"), "nccl"],
                         env=env, timeout=300, capture_output=True, text=True)
    assert ddp.returncode == 0, ddp.stdout[-2000:] + ddp.stderr[-4000:]
    run = json.load(open(tmp_path / "two.json"))
    assert run["devices"] == ["cuda:0", "cuda:1"] and sum(map(sum, run["hist"].values())) == 300 * 128


def test_sampled_time_ranges_stay_inside_windows():
    res = train_policy({"pt": task(0), "pm": task(1)}, AdmissionWindows.e4p(t_pm=0.62, sources=["pt", "pm"]),
                       config=small_config(steps=50))
    lo, hi = res.t_ranges["pm"]
    assert 0.62 <= lo < 0.65 and 0.97 < hi <= 1.0
    assert res.t_ranges["pt"][0] < 0.05


@pytest.mark.parametrize("bad,says", [
    ({"checkpoint_every": 0}, "checkpoint_every must be a whole number, at least 1, got 0"),  # ZeroDivisionError
    ({"log_every": 0}, "log_every must be a whole number, at least 1, got 0"),  # at the first step
    ({"lr": 0.0}, r"lr must be a number in \(0, inf\), got 0.0"),  # trained nothing, quietly
    ({"steps": -1}, "steps must be a whole number, at least 1, got -1"),
    ({"warmup": -5}, "warmup must be a whole number, at least 0, got -5"),
    ({"ema_decay": 1.0}, r"ema_decay must be a number in \[0, 1\), got 1.0"),
    ({"time_law": "gauss"}, "time_law must be 'uniform' or 'beta', got 'gauss'"),
])
def test_a_training_config_out_of_range_is_named_by_its_field(bad, says):
    with pytest.raises(ValueError, match=says):
        TrainConfig(**bad)


def test_loss_weights_are_checked_as_source_weights_are():
    # a negative weight was taken as given: gradient ascent on that source's loss
    pt = gaussian_chunks(10, 5, 4, 2, 0.5, seed=1)
    for weights, says in (({"pt": -1}, r"loss weight of 'pt' must be a number in \[0, inf\), got -1"),
                          ({"pt": float("nan")}, "loss weight of 'pt' must be a number"),
                          ({"pm": 0.5}, r"loss weights name sources without data: \['pm'\]")):
        with pytest.raises(ValueError, match=says):
            train_policy({"pt": pt}, AdmissionWindows.native(["pt"]), config=TrainConfig(steps=2),
                         loss_weights=weights)
