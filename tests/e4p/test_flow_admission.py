import re

import numpy as np
import pytest
import torch
from scipy import stats

from e4p.admission import AdmissionWindows, TimeSampler, source_weights
from e4p.flow import action_readout, euler_sample, interpolate, sample_beta, target_velocity


def test_path_velocity_and_readout_are_consistent():
    g = torch.Generator().manual_seed(0)
    a, eps, t = torch.randn(8, 5, 2, generator=g), torch.randn(8, 5, 2, generator=g), torch.rand(8, generator=g)
    x = interpolate(a, eps, t)
    # the exact velocity reads back the clean action at every t
    torch.testing.assert_close(action_readout(x, target_velocity(a, eps), t), a)
    torch.testing.assert_close(interpolate(a, eps, torch.zeros(8)), a)
    torch.testing.assert_close(interpolate(a, eps, torch.ones(8)), eps)


def test_euler_integrates_a_constant_velocity_field_exactly():
    target = torch.tensor([[1.0, -2.0]])
    noise = torch.zeros(1, 2)
    # v = ε − a with ε = x_1 = 0: straight line to the target
    out = euler_sample(lambda x, c, t: noise - target, torch.zeros(1, 0), (1, 2), steps=10, noise=noise)
    torch.testing.assert_close(out, target)


def test_beta_time_law_matches_openpi():
    t = sample_beta(200_000, generator=torch.Generator().manual_seed(0)).numpy()
    x = (t - 0.001) / 0.999
    assert stats.kstest(x, stats.beta(1.5, 1).cdf).pvalue > 0.01
    assert t.min() >= 0.001 and t.max() <= 1.0


@pytest.mark.parametrize("law", ["uniform", "beta"])
def test_each_source_samples_only_its_window(law):
    w = AdmissionWindows.e4p(t_pm=0.6, t_tm=0.35)
    sampler = TimeSampler(w, ["pt", "pm", "tm"], law)
    g = torch.Generator().manual_seed(1)
    src = torch.randint(0, 3, (300_000,), generator=g)
    t = sampler.sample(src, g).numpy()
    src = src.numpy()
    for i, (lo, hi) in enumerate([(0, 1), (0.6, 1), (0, 0.35)]):
        ts = t[src == i]
        assert ts.min() >= lo and ts.max() <= hi
        if law == "uniform":
            assert stats.kstest(ts, stats.uniform(lo, hi - lo).cdf).pvalue > 0.01
        else:
            # truncated Beta: CDF renormalised on the window
            b = stats.beta(1.5, 1, loc=0.001, scale=0.999)
            cdf = lambda x: (b.cdf(x) - b.cdf(lo)) / (b.cdf(hi) - b.cdf(lo))
            assert stats.kstest(ts, cdf).pvalue > 0.01


@pytest.mark.parametrize("window,msg", [((0.5, 0.5), "empty"), ((0.7, 0.2), "empty"), ((-0.1, 0.5), "inside"),
                                        ((0.2, 1.5), "inside"), (("a", 1), "pair")])
def test_bad_windows_are_refused_with_a_reason(window, msg):
    with pytest.raises(ValueError, match=msg):
        AdmissionWindows({"pt": (0, 1), "pm": window})


def test_window_constructors_and_source_weights():
    assert AdmissionWindows.native(["pt", "pm"]).to_dict() == {"pt": [0, 1], "pm": [0, 1]}
    assert AdmissionWindows.opposite(0.6, 0.4).to_dict() == {"pt": [0, 1], "pm": [0, 0.6], "tm": [0.4, 1]}
    with pytest.raises(ValueError, match="needs t_tm"):
        AdmissionWindows.e4p(t_pm=0.5)
    with pytest.raises(ValueError, match="opposite admission of pm needs t_pm"):  # was "got (0.0, None)"
        AdmissionWindows.opposite(t_tm=0.5)


@pytest.mark.parametrize("make,t_pm,t_tm,says", [
    # diagnose_pm's t_pm = 1 (pm told from pt at every flow time) passed on as the README does: was
    # "window for 'pm' is [1.0, 1.0], which is empty"
    (AdmissionWindows.e4p, np.float64(1.0), 0.4, "t_pm = 1 admits pm nowhere under ε4P admission"),
    (AdmissionWindows.e4p, 0.7, np.float32(0.0), "t_tm = 0 admits tm nowhere under ε4P admission"),
    (AdmissionWindows.opposite, 0.0, 0.4, "t_pm = 0 admits pm nowhere under opposite admission"),
])
def test_a_boundary_at_an_end_of_the_axis_says_to_train_without_its_source(make, t_pm, t_tm, says):
    with pytest.raises(ValueError, match=says) as e:
        make(t_pm=t_pm, t_tm=t_tm)
    source = says.split()[4]
    assert f"train without {source}, e.g. sources {[s for s in ('pt', 'pm', 'tm') if s != source]}" in str(e.value)
    # and without it, the other windows are as the boundaries put them
    kept = make(t_pm=t_pm, t_tm=t_tm, sources=[s for s in ("pt", "pm", "tm") if s != source]).to_dict()
    assert source not in kept and kept["pt"] == [0, 1]
    assert source_weights({"pt": 300, "pm": 100}) == {"pt": 0.75, "pm": 0.25}
    assert source_weights({"pt": 300, "pm": 100}, {"pt": 1, "pm": 1}) == {"pt": 0.5, "pm": 0.5}
    with pytest.raises(ValueError, match="without data"):
        source_weights({"pt": 1}, {"tm": 1})
    with pytest.raises(ValueError, match=r"\['pt'\] missing"):  # π = 0 for pt, unsaid
        source_weights({"pt": 300, "pm": 100}, {"pm": 1})
    assert source_weights({"pt": 300, "pm": 100}, {"pt": 0, "pm": 1}) == {"pt": 0.0, "pm": 1.0}


def test_sample_time_stands_in_for_a_policys_own_draw_for_one_batch():
    """For LeRobot's pi0/pi0.5, which draw t in `model.sample_time(bsize, device)`: the batch's
    sources' windows, and a clear error where the policy draws for another batch size."""
    sampler = TimeSampler(AdmissionWindows.e4p(t_pm=0.7, t_tm=0.3), ["pt", "pm", "tm"])
    index = torch.tensor([1, 2, 0, 1] * 250)
    draw = sampler.sample_time(index, generator=torch.Generator().manual_seed(0))
    t = draw(len(index), "cpu")
    assert t.device.type == "cpu" and t.shape == (1000,)
    assert (t[index == 1] >= 0.7).all() and (t[index == 2] <= 0.3).all() and t[index == 0].min() < 0.1
    with pytest.raises(ValueError, match="draws times for 3 examples but the batch's source_index has 1000"):
        draw(3, "cpu")


def test_sample_takes_a_trainers_index_as_it_comes_and_names_a_bad_one():
    """A trainer's batch holds source_index as a tensor (on its GPU by then), an array or a
    list; an index outside the sources is refused by name, not an IndexError (or, on a GPU, a
    device-side assert that ends the process's CUDA context)."""
    sampler = TimeSampler(AdmissionWindows.e4p(t_pm=0.7, t_tm=0.3), ["pt", "pm", "tm"])
    as_tensor = sampler.sample(torch.tensor([1, 2, 0]), torch.Generator().manual_seed(3))
    for index in ([1, 2, 0], np.array([1, 2, 0]), torch.tensor([1.0, 2.0, 0.0])):
        assert torch.equal(sampler.sample(index, torch.Generator().manual_seed(3)), as_tensor)
    assert as_tensor[0] >= 0.7 and as_tensor[1] <= 0.3
    for bad, msg in (([0, 3], r"holds \[3\]; the sampler's sources are 0: pt, 1: pm, 2: tm"),
                     ([-1], r"holds \[-1\]"), ([0.5], "whole numbers"), (torch.tensor([True]), "integer")):
        with pytest.raises(ValueError, match=msg):
            sampler.sample(bad)
    # printed, it says the order a trainer's index follows (it printed its address)
    assert repr(sampler) == "TimeSampler(0: pt [0, 1], 1: pm [0.7, 1], 2: tm [0, 0.3], law='uniform')"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("law", ["uniform", "beta"])
def test_sample_on_a_gpu_batch_returns_there_with_the_cpu_draw(law):
    sampler = TimeSampler(AdmissionWindows.e4p(t_pm=0.7, t_tm=0.3), ["pt", "pm", "tm"], law)
    index = torch.tensor([1, 2, 0, 1] * 8)
    on_cpu = sampler.sample(index, torch.Generator().manual_seed(5))
    on_gpu = sampler.sample(index.cuda(), torch.Generator().manual_seed(5))
    assert on_gpu.device.type == "cuda" and torch.equal(on_gpu.cpu(), on_cpu)
    draw = sampler.sample_time(index.cuda(), torch.Generator().manual_seed(5))
    assert torch.equal(draw(len(index), "cuda").cpu(), on_cpu)


@pytest.mark.parametrize("t_pm,t_tm,says", [
    (1.2, 0.4, "t_pm = 1.2 is not a flow time"),  # was "window for 'pm' is [1.2, 1.0]"
    (0.7, float("nan"), "t_tm = nan is not a flow time"),
    (0.7, -0.1, "t_tm = -0.1 is not a flow time"),
    ("0.7", 0.4, "t_pm = '0.7' is not a flow time"),
])
def test_a_boundary_off_the_axis_is_named_as_given(t_pm, t_tm, says):
    for make in (AdmissionWindows.e4p, AdmissionWindows.opposite):
        with pytest.raises(ValueError, match=re.escape(says + ": a boundary lies in [0, 1]")):
            make(t_pm=t_pm, t_tm=t_tm)
