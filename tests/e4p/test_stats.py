import numpy as np
import pytest
from sklearn.metrics import roc_auc_score

from e4p.stats import (auc_from_pairs, cluster_bootstrap_counts, episode_pair_counts, first_within,
                       isotonic_nonincreasing, last_nonnegative, permutation_p_values)


@pytest.mark.parametrize("ties", [False, True])
def test_episode_pair_auc_equals_weighted_mann_whitney(ties):
    rng = np.random.default_rng(0)
    s = rng.normal(size=3000) + np.repeat(rng.normal(size=60) * 0.3, 50)
    s = np.round(s, 1) if ties else s
    g = np.repeat(np.arange(60), 50)
    ids, sizes, A = episode_pair_counts(s, g)
    pos = ids % 2 == 0
    y = g % 2 == 0
    assert auc_from_pairs(A, sizes, pos) == pytest.approx(roc_auc_score(y, s))
    c = cluster_bootstrap_counts(pos, 5, rng)
    got = auc_from_pairs(A, sizes, pos, c)
    want = [roc_auc_score(y, s, sample_weight=cb[g]) for cb in c]
    np.testing.assert_allclose(got, want)
    # the multiplicities resample within each class: class sizes are kept
    assert (c[:, pos].sum(1) == pos.sum()).all() and (c[:, ~pos].sum(1) == (~pos).sum()).all()


def test_cross_fitted_auc_compares_only_episodes_one_classifier_scored():
    # two folds whose classifiers score on different scales: fold 1's scores are fold 0's + 10, so
    # pooling them ranks every fold-1 episode above every fold-0 one whatever its label
    rng = np.random.default_rng(1)
    g = np.repeat(np.arange(24), 30)
    fold = (np.arange(24) >= 12).astype(int)
    pos = np.arange(24) % 3 == 0
    s = rng.normal(size=len(g)) + 0.8 * pos[g] + 10.0 * fold[g]
    ids, sizes, A = episode_pair_counts(s, g)
    same = fold[:, None] == fold[None, :]
    wins = pairs = 0.0
    for f in (0, 1):  # Σ_k wins_k / Σ_k pairs_k, each fold's Mann-Whitney count from scratch
        at = fold[g] == f
        p, n = s[at & pos[g]], s[at & ~pos[g]]
        wins += (p[:, None] > n[None, :]).sum()
        pairs += len(p) * len(n)
    assert auc_from_pairs(A, sizes, pos, comparable=same) == pytest.approx(wins / pairs)
    assert auc_from_pairs(A, sizes, pos) == pytest.approx(roc_auc_score(pos[g], s))  # pooled: another number
    assert abs(wins / pairs - roc_auc_score(pos[g], s)) > 0.01
    c = cluster_bootstrap_counts(2 * fold + pos, 4, rng)  # resampled within each fold's class
    want = []
    for cb in c:
        w = cb[g]
        num = den = 0.0
        for f in (0, 1):
            at = fold[g] == f
            P, N = at & pos[g], at & ~pos[g]
            num += (w[P][:, None] * w[N][None, :] * (s[P][:, None] > s[N][None, :])).sum()
            den += w[P].sum() * w[N].sum()
        want.append(num / den)
    np.testing.assert_allclose(auc_from_pairs(A, sizes, pos, c, same), want)


def test_crossings_and_monotone_fit():
    t = np.array([0.0, 0.5, 1.0])
    assert first_within(t, np.array([0.3, 0.1, 0.0]), 0.05) == pytest.approx(0.5 + 0.05 / 0.1 * 0.5)
    assert first_within(t, np.array([0.3, 0.2, 0.1]), 0.05) is None
    assert last_nonnegative(t, np.array([1.0, -1.0, -2.0]))[0] == pytest.approx(0.25)
    np.testing.assert_allclose(isotonic_nonincreasing(np.array([3, 1, 2, 0.0])), [3, 1.5, 1.5, 0])


def test_the_floored_monotone_fit_is_the_bounded_least_squares_curve():
    # f = floor + (ones above the diagonal) @ u with u ≥ 0 spans exactly the non-increasing curves never
    # below the floor: lsq_linear solves that problem outright, against which the clipped pooling is held
    from scipy.optimize import lsq_linear

    rng = np.random.default_rng(0)
    L = np.triu(np.ones((12, 12)))
    for _ in range(50):
        y = 0.5 + rng.normal(0.0, 0.2, 12) + np.linspace(0.3, -0.3, 12) * rng.uniform()
        w = rng.uniform(0.5, 2.0, 12)
        sw = np.sqrt(w)
        u = lsq_linear(sw[:, None] * L, sw * (y - 0.5), bounds=(0, np.inf), tol=1e-12, method="bvls").x
        np.testing.assert_allclose(isotonic_nonincreasing(y, w, floor=0.5), 0.5 + L @ u, atol=1e-9)
    assert isotonic_nonincreasing(np.array([0.17, 0.3, 0.45, 0.5]), floor=0.5).tolist() == [0.5] * 4


def test_curves_that_cross_back_at_high_noise_keep_the_papers_t_tm_and_say_so():
    t = np.linspace(0.0, 1.0, 11)  # grid step 0.1
    # down through 0 between 0.3 and 0.4 (at 0.35), back up between 0.7 and 0.8 (at 0.75), down at 0.95
    diff = np.array([1.0, 0.6, 0.3, 0.1, -0.1, -0.2, -0.2, -0.1, 0.1, 0.1, -0.1])
    value, warning = last_nonnegative(t, diff)
    assert value == pytest.approx(0.95)  # max{t : d_act ≥ d_ctx}, as the contract says
    assert "cross more than once" in warning and "t = 0.350" in warning and "up to t = 0.950" in warning
    # back above d_ctx up to t = 1 (an undertrained probe, whose readout at t = 1 still sees the noise)
    value, warning = last_nonnegative(t, np.array([1.0, 0.6, 0.3, 0.1, -0.1, -0.2, -0.2, -0.1, 0.1, 0.2, 0.3]))
    assert value == 1.0 and "up to t = 1.000" in warning
    # noise flickering around one crossing is no second crossing
    value, warning = last_nonnegative(t, np.array([1.0, 0.6, 0.3, -0.05, 0.05, -0.2, -0.3, -0.4, -0.5, -0.6, -0.7]))
    assert value == pytest.approx(0.42) and warning is None
    # one clean crossing
    assert last_nonnegative(t, np.linspace(1.0, -1.0, 11)) == (pytest.approx(0.5), None)


def test_permutation_p_values_adjust_for_every_point_read():
    rng = np.random.default_rng(0)
    n = 20000
    null = rng.standard_normal((n, 5))
    cut = np.quantile(null, 0.99, axis=0)  # each point's observation beaten by 1 % of the null
    p, p_global = permutation_p_values(cut, null)
    np.testing.assert_allclose(p, (1 + (null >= cut).sum(0)) / (1 + n))
    assert np.abs(p - 0.01).max() < 1e-3
    # 5 independent points alike: the most extreme of 5 observations each beaten by 1 % of its null is
    # beaten by chance with probability 1 - 0.99⁵ (Šidák), to sampling error
    exact = 1 - 0.99**5
    assert abs(p_global - exact) < 4 * np.sqrt(exact * (1 - exact) / n), p_global
    # 5 copies of one point: one test, nothing to adjust
    p, p_global = permutation_p_values(np.repeat(cut[:1], 5), np.repeat(null[:, :1], 5, 1))
    assert p_global == pytest.approx(p[0]) and p[0] == pytest.approx(0.01, abs=1e-3)
    # beyond every permutation at one point: the smallest p-value 200 permutations allow, however many
    # other points there are (ranks alone, min-P, would give the number of rows topping some point)
    p, p_global = permutation_p_values(np.r_[10.0, np.zeros(23)], rng.standard_normal((200, 24)))
    assert p[0] == p_global == 1 / 201
    # one-sided: an observation below the whole null is not extreme at all
    p, p_global = permutation_p_values(np.full(5, -10.0), null)
    assert p.tolist() == [1.0] * 5 and p_global == 1.0
