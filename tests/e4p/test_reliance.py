"""t_tm against exact answers: the optimal denoiser for Gaussian actions given context."""

import numpy as np
import pytest
import torch

from e4p.data import Chunks
from e4p.reliance import curves_from_deltas, diagnose_tm, partner_map

H, D_ACT, K, S = 4, 2, 3, 0.5


def gaussian_task(n_episodes=400, per=10, seed=0, w_scale=0.4):
    """a | c ~ N(W c, S² I), one context per episode."""
    rng = np.random.default_rng(seed)
    W = rng.normal(size=(H * D_ACT, K)) * w_scale
    c = np.repeat(rng.normal(size=(n_episodes, K)), per, 0)
    a = c @ W.T + S * rng.normal(size=(len(c), H * D_ACT))
    return Chunks.from_arrays(a.reshape(-1, H, D_ACT), c, np.repeat(np.arange(n_episodes), per)), W


def optimal_velocity(W):
    Wt = torch.tensor(W, dtype=torch.float32)

    def velocity(x, c, t):
        tt = t[:, None]
        v = (1 - tt) ** 2 * S**2 + tt**2
        k = (1 - tt) * S**2 / v  # posterior gain of E[a | x_t, c]
        mu = c @ Wt.T
        ahat = (1 - k * (1 - tt)) * mu + k * x.flatten(1)
        return ((x.flatten(1) - ahat) / tt.clamp_min(1e-6)).reshape(x.shape)

    return velocity


def exact_curves(t, W):
    """E δ_act / E δ_both and E δ_ctx / E δ_both in closed form (ratio of expectations)."""
    D = H * D_ACT
    M = 2 * (W**2).sum()  # E‖μ_i − μ_j‖² for independent contexts
    v = (1 - t) ** 2 * S**2 + t**2
    k = (1 - t) * S**2 / v
    alpha = 1 - k * (1 - t)
    e_act = k**2 * (2 * D * v + (1 - t) ** 2 * M)
    e_ctx = alpha**2 * M
    e_both = (alpha + k * (1 - t)) ** 2 * M + k**2 * 2 * D * v
    return e_act / e_both, e_ctx / e_both


@pytest.mark.parametrize("w_scale", [0.4, 0.8])
def test_probe_recovers_exact_curves_and_crossing(w_scale):
    chunks, W = gaussian_task(w_scale=w_scale)
    res = diagnose_tm(optimal_velocity(W), chunks, n_chunks=4000, seed=0)
    d_act, d_ctx = exact_curves(res.t, W)
    assert np.abs(res.d_act - d_act).max() < 0.02
    assert np.abs(res.d_ctx - d_ctx).max() < 0.02
    fine = np.linspace(0, 1, 200001)
    a, c = exact_curves(fine, W)
    t_exact = fine[np.flatnonzero(a >= c)[-1]]
    assert abs(res.t_tm - t_exact) < 0.02, (res.t_tm, t_exact)
    assert res.t_tm_ci[0] - 0.01 <= t_exact <= res.t_tm_ci[1] + 0.01
    assert len(res.t_tm_per_map) == 5 and not res.warnings


def test_default_protocol_is_batched_and_close():
    chunks, W = gaussian_task()
    calls = []
    vel = optimal_velocity(W)

    def counting(x, c, t):
        calls.append(len(x))
        return vel(x, c, t)

    res = diagnose_tm(counting, chunks, seed=1)  # the paper's 256 chunks, 5 maps, 24 points
    assert len(calls) == 24  # one batched forward pass per grid point
    assert res.n_chunks == 256 and res.n_partner_maps == 5
    fine = np.linspace(0, 1, 20001)
    a, c = exact_curves(fine, W)
    assert abs(res.t_tm - fine[np.flatnonzero(a >= c)[-1]]) < 0.05


def test_partners_come_from_other_episodes():
    ep = np.repeat(np.arange(7), [1, 5, 2, 9, 3, 3, 1])
    rng = np.random.default_rng(0)
    for _ in range(20):
        j = partner_map(ep, rng)
        assert (ep[j] != ep).all()


def test_never_crossing_is_reported():
    t = np.linspace(0, 1, 5)
    ones = np.ones((1, 10, 5))
    res = curves_from_deltas(t, 2 * ones, ones, 3 * ones)
    # at t = 1 a trained probe ignores the noised action: reliance on it everywhere says to train longer
    assert res.t_tm == 1.0 and "action reliance dominates" in res.warnings[0] and "train_steps" in res.warnings[0]
    assert repr(res) == ("RelianceResult(t_tm=1.000 [1.000, 1.000], 5 flow times, 10 chunks, 1 partner maps)"
                         f"\n  warning: {res.warnings[0]}")
    res = curves_from_deltas(t, ones, 2 * ones, 3 * ones)
    assert res.t_tm == 0.0 and "context reliance dominates" in res.warnings[0]


def test_a_velocity_that_diverged_or_answers_another_shape_is_refused():
    """A lab's own model that returns NaN read as t_tm = 0 ("context dominates at every t"), and a
    [B, d] answer broadcast against [B, H, d] far from where it came from."""
    chunks, W = gaussian_task(n_episodes=20)
    vel = optimal_velocity(W)

    def nan_at_high_noise(x, c, t):
        v = vel(x, c, t)
        return torch.where(t[:, None, None] > 0.5, torch.full_like(v, float("nan")), v)

    with pytest.raises(ValueError, match="NaN or infinite values at t = 0.750"):
        diagnose_tm(nan_at_high_noise, chunks, n_chunks=32, n_flow_times=5, n_bootstrap=10)
    with pytest.raises(ValueError, match=r"shape \(640, 2\) for x_t of shape \(640, 4, 2\)"):
        diagnose_tm(lambda x, c, t: vel(x, c, t)[:, 0], chunks, n_chunks=32, n_flow_times=5, n_bootstrap=10)


def test_counts_out_of_range_are_named_by_their_parameter():
    chunks, W = gaussian_task(n_episodes=20)
    for bad, says in (({"n_flow_times": 1}, "n_flow_times must be a whole number, at least 2, got 1"),
                      ({"n_chunks": 0}, "n_chunks must be a whole number, at least 1, got 0"),
                      ({"n_partner_maps": 0}, "n_partner_maps must be a whole number, at least 1, got 0"),
                      ({"batch_size": 0}, "batch_size must be a whole number, at least 1, got 0")):
        with pytest.raises(ValueError, match=says):
            diagnose_tm(optimal_velocity(W), chunks, **{"n_bootstrap": 10, **bad})


def test_deltas_measured_elsewhere_must_be_squared_distances():
    t = np.linspace(0, 1, 5)
    ones = np.ones((1, 10, 5))
    nan = ones.copy()
    nan[0, 3, 4] = np.nan
    with pytest.raises(ValueError, match="d_ctx holds NaN or infinite values"):
        curves_from_deltas(t, ones, nan, 3 * ones)
    with pytest.raises(ValueError, match="d_both holds negative values"):
        curves_from_deltas(t, ones, ones, -ones)
    with pytest.raises(ValueError, match=r"\[maps, chunks, 5 flow times\]"):
        curves_from_deltas(t, ones[..., :4], ones[..., :4], ones[..., :4])


def test_t_tm_interval_holds_the_exact_t_tm_as_often_as_it_says():
    """60 draws of 40 episodes of 10 chunks (one context each), each probed by the exact denoiser:
    the 95% interval must hold the exact t_tm in about 95% of them. Resampling chunks one by one
    held it in 34% (chunks of one episode share its context, and every partner comes from the same
    40 episodes); whole episodes, each pair weighed by both its ends', hold it in 94% (200 draws)."""
    fine = np.linspace(0, 1, 200001)
    held = []
    for seed in range(60):
        chunks, W = gaussian_task(n_episodes=40, per=10, seed=seed)
        a, c = exact_curves(fine, W)
        t_exact = fine[np.flatnonzero(a >= c)[-1]]
        lo, hi = diagnose_tm(optimal_velocity(W), chunks, seed=seed).t_tm_ci
        held.append(lo <= t_exact <= hi)
    assert 0.85 <= np.mean(held) <= 1.0, np.mean(held)


def _deltas(n_episodes, copies, seed=0):
    """One chunk an episode, written `copies` times in it: deltas [1 map, chunks, 6 t], with d_act
    falling and d_ctx rising, so the curves cross once; partners one episode on."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, 6)
    act = rng.gamma(4, size=(n_episodes, 1)) * (1 - t)
    ctx = rng.gamma(4, size=(n_episodes, 1)) * t
    episodes = np.arange(n_episodes)
    rep = lambda x: np.repeat(x, copies, axis=0)  # noqa: E731
    d_act, d_ctx = rep(act)[None], rep(ctx)[None]
    return t, d_act, d_ctx, d_act + d_ctx, rep(episodes), rep((episodes + 1) % n_episodes)[None]


def test_an_episode_bootstrap_does_not_narrow_as_an_episode_holds_more_chunks():
    """Chunks of one episode written out 10 times over are no more evidence than one: the episode
    bootstrap's bands are exactly those of one chunk an episode, where resampling chunks one by one
    narrowed them about √10-fold."""
    t, a, c, b, ep, partner = _deltas(30, 1)
    one = curves_from_deltas(t, a, c, b, episodes=ep, partner_episodes=partner)
    t, a, c, b, ep, partner = _deltas(30, 10)
    ten = curves_from_deltas(t, a, c, b, episodes=ep, partner_episodes=partner)
    for name in ("d_act_low", "d_act_high", "d_ctx_low", "d_ctx_high"):
        np.testing.assert_allclose(getattr(ten, name), getattr(one, name), rtol=1e-12)
    assert ten.t_tm_ci == pytest.approx(one.t_tm_ci, rel=1e-12) and ten.t_tm == one.t_tm
    by_chunk = curves_from_deltas(t, a, c, b)
    assert (by_chunk.d_act_high - by_chunk.d_act_low)[1] < 0.5 * (one.d_act_high - one.d_act_low)[1]
    with pytest.raises(ValueError, match="give both episodes and partner_episodes"):
        curves_from_deltas(t, a, c, b, episodes=ep)
    with pytest.raises(ValueError, match=r"partner_episodes \[1, 300\]"):
        curves_from_deltas(t, a, c, b, episodes=ep, partner_episodes=partner[:, :5])


def test_a_resample_that_forms_no_pair_is_not_read_as_t_tm_1():
    """Of 3 episodes, one resample in 9 draws one episode three times, and no chunk of it has a
    partner in it: its sums are 0, and 0 ≥ 0 read as d_act ≥ d_ctx everywhere, t_tm = 1, which put
    the interval's top at 1 for curves where context dominates at every t (t_tm = 0)."""
    t = np.linspace(0, 1, 5)
    ones = np.ones((1, 3, 5))
    res = curves_from_deltas(t, ones, 2 * ones, 3 * ones, episodes=np.arange(3),
                             partner_episodes=np.array([[1, 2, 0]]))
    assert res.t_tm == 0.0 and res.t_tm_ci == (0.0, 0.0)


def test_chunks_that_run_past_their_episodes_end_are_not_probed(capsys):
    """Eight of each episode's ten chunks start on its last frame: their one action repeated is not
    the law the policy models (nor what one trained with the padding masked was taught to output).
    Probed, they moved t_tm to 0.380 [0.372, 0.388], off the exact 0.395; the whole chunks alone
    read it within their interval."""
    chunks, W = gaussian_task(n_episodes=400, per=10, seed=0)
    padded = (np.arange(len(chunks)) % 10) >= 2
    a = chunks.actions.copy()
    a[padded, 1:] = a[padded, :1]
    mask = np.ones((len(chunks), H), bool)
    mask[padded, 1:] = False
    res = diagnose_tm(optimal_velocity(W), Chunks.from_arrays(a, chunks.context, chunks.episode, mask=mask),
                      n_chunks=2000, seed=0, progress=True)
    bar = capsys.readouterr().err  # progress=True: a bar that ends on the answer
    assert "diagnose_tm: 100%" in bar and f"t_tm = {res.t_tm:.4f}" in bar, bar
    fine = np.linspace(0, 1, 200001)
    d_act, d_ctx = exact_curves(fine, W)
    t_exact = fine[np.flatnonzero(d_act >= d_ctx)[-1]]
    assert res.t_tm_ci[0] <= t_exact <= res.t_tm_ci[1], (res.t_tm_ci, t_exact)
    assert res.n_chunks == 800  # the whole chunks, two an episode
    with pytest.raises(ValueError, match="no probed chunk of 4 steps lies inside one episode"):
        diagnose_tm(optimal_velocity(W), Chunks.from_arrays(a[padded], chunks.context[padded], chunks.episode[padded],
                                                            mask=mask[padded]))


def test_resamples_whose_curves_cross_back_at_high_noise_are_said_to_mark_an_undertrained_probe():
    """d_act dips below d_ctx and, at t = 1, ends just under it on average: the curves of all the
    data cross once. But half the episodes end above (a probe that has not learned to cancel the
    noise for them), so a third of the resamples cross back and t_tm's interval reaches 1, which
    said nothing of why. Episodes alike at the end (the same mean) give no such warning."""
    t = np.linspace(0, 1, 11)
    for ends, warned in ((np.tile([0.6, 1.3], 10), True), (np.full(20, 0.95), False)):
        d_act = ((1 - t) ** 2 + t**2 * ends[:, None])[None]
        d_ctx = np.broadcast_to(np.sqrt(t), d_act.shape)
        res = curves_from_deltas(t, d_act, d_ctx, np.ones_like(d_act), episodes=np.arange(20),
                                 partner_episodes=((np.arange(20) + 1) % 20)[None])
        assert 0.2 < res.t_tm < 0.4 and (res.t_tm_ci[1] == 1.0) == warned, res.t_tm_ci
        assert bool(res.warnings) == warned, res.warnings
        if warned:
            assert "d_act is above d_ctx again at high noise" in res.warnings[0] and "train_steps" in res.warnings[0]


@pytest.mark.parametrize("width", [0, 3])
def test_chunks_whose_context_never_changes_are_refused_rather_than_read_as_t_tm_1(width):
    # with nothing to swap d_ctx is 0 at every t: t_tm read 1 with advice to train the probe longer
    chunks, W = gaussian_task(n_episodes=50)
    same = Chunks.from_arrays(chunks.actions, np.ones((len(chunks), width)), chunks.episode)
    with pytest.raises(ValueError, match="t_tm cannot be read from these chunks: their context is "
                       + ("empty" if width == 0 else "the same in every frame")):
        diagnose_tm(optimal_velocity(W[:, :width]), same)
    varied = Chunks.from_arrays(chunks.actions, chunks.context[:, :width] if width else chunks.context[:, :1],
                                chunks.episode)
    assert diagnose_tm(optimal_velocity(W[:, :max(width, 1)]), varied, n_bootstrap=20).t_tm < 1
