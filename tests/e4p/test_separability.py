"""t_pm against exact answers: Gaussian actions whose AUC(t) has a closed form."""

import re

import numpy as np
import pytest
from scipy import stats

from e4p.data import Chunks, Frames
from e4p.data.chunks import make_chunks
from e4p.nn import Diverged
from e4p.separability import (TimeConditionedClassifier, _disagreeing_fold, _pool_held_out, _Pooled, diagnose_pm,
                             fitted)
from e4p.stats import first_within

from ..helpers import gaussian_chunks

GRID_FINE = np.linspace(0, 1, 200001)


def exact_auc_variance(t, r, D):
    """pt ~ N(0, I), pm ~ N(0, r²I) in D dims: AUC(t) = P(F(D, D) > v1/v2)."""
    v1 = t**2 + (1 - t) ** 2
    v2 = t**2 + (1 - t) ** 2 * r**2
    return stats.f.sf(v1 / v2, D, D)


def exact_t_pm(curve, sigma=0.05):
    return float(GRID_FINE[np.argmax(np.abs(curve - 0.5) <= sigma)])


@pytest.mark.parametrize("s1,s2,H,d", [(1.0, 1.5, 4, 2), (0.5, 1.0, 2, 2), (2.0, 2.6, 8, 2)])
def test_variance_mismatch_matches_closed_form(s1, s2, H, d):
    pt = gaussian_chunks(200, 20, H, d, s1, seed=1)
    pm = gaussian_chunks(200, 20, H, d, s2, seed=2)
    res = diagnose_pm(pt, pm, seed=0)
    exact = exact_auc_variance(res.t, s2 / s1, H * d)
    inside = (exact >= res.ci_low - 0.005) & (exact <= res.ci_high + 0.005)
    assert inside.mean() >= 0.8, list(zip(res.t.round(2), res.auc.round(3), exact.round(3)))
    assert np.abs(res.auc - exact).max() < 0.05
    t_exact = exact_t_pm(exact_auc_variance(GRID_FINE, s2 / s1, H * d))
    assert abs(res.t_pm - t_exact) < 0.05, (res.t_pm, t_exact)
    assert res.t_pm_ci[0] <= res.t_pm <= res.t_pm_ci[1]
    # separable at t = 0, chance at t = 1: small p there; at t = 1 x_t is the noise alone, p uniform
    # on (0, 1], so a 1 % bound (5 % failed one case in 50 of these seeds' draws, as it should)
    assert res.p_value[0] < 0.01 and res.p_value[-1] > 0.01
    assert (np.diff(res.auc_fit) <= 1e-12).all()  # the monotone fit never rises


def _mc_bayes_auc(t, H, d, m, tau, n=40000, seed=0):
    """Bayes-optimal AUC by Monte Carlo: QDA with the true means and covariances."""
    rng = np.random.default_rng(seed)
    D = H * d
    # offset shared by the H steps of a dimension: covariance τ²(J_H ⊗ I_d) on top of I
    share = np.kron(np.ones((H, H)), np.eye(d))
    out = []
    for tk in t:
        c_pt = np.eye(D)
        c_pm = (1 - tk) ** 2 * (np.eye(D) + tau**2 * share) + tk**2 * np.eye(D)
        c_pt = (1 - tk) ** 2 * c_pt + tk**2 * np.eye(D)
        mu = np.full(D, (1 - tk) * m)
        x0 = rng.multivariate_normal(np.zeros(D), c_pt, n)
        x1 = rng.multivariate_normal(mu, c_pm, n)
        l_pt, l_pm = stats.multivariate_normal(np.zeros(D), c_pt), stats.multivariate_normal(mu, c_pm)
        s0, s1 = l_pm.logpdf(x0) - l_pt.logpdf(x0), l_pm.logpdf(x1) - l_pt.logpdf(x1)
        out.append(stats.mannwhitneyu(s1, s0).statistic / n**2)
    return np.array(out)


def test_mean_shift_offsets_match_monte_carlo_bayes():
    H, d, m, tau = 4, 2, 0.3, 0.4
    pt = gaussian_chunks(200, 20, H, d, 1.0, seed=3)
    pm = gaussian_chunks(200, 20, H, d, 1.0, seed=4, offset_scale=tau, offset_mean=m)
    # the pt-normalised space is the raw one here (pt is standard normal): normalise off to match the exact law
    res = diagnose_pm(pt, pm, seed=0, normalize=False)
    bayes = _mc_bayes_auc(res.t, H, d, m, tau)
    assert np.abs(res.auc - bayes).max() < 0.05, list(zip(res.auc.round(3), bayes.round(3)))
    assert (res.auc <= bayes + 0.02).mean() > 0.9  # no classifier beats Bayes beyond noise
    fine = np.interp(GRID_FINE, res.t, bayes)
    assert abs(res.t_pm - exact_t_pm(fine)) < 0.05


def test_identical_sources_are_at_chance_everywhere():
    pt = gaussian_chunks(60, 10, 2, 2, 1.0, seed=5)
    pm = gaussian_chunks(60, 10, 2, 2, 1.0, seed=6)
    res = diagnose_pm(pt, pm, seed=0, n_bootstrap=50)
    assert res.t_pm == 0.0 and np.abs(res.auc - 0.5).max() < 0.08


def test_sources_of_one_action_law_in_episodes_of_other_lengths_are_at_chance():
    """pm of pt's very law, N(0, I) i.i.d. per frame, in episodes a fifth as long (a handheld
    device's quicker demos): the exact AUC is 0.5 at every t, so t_pm = 0. The chunks that run past
    an episode's end repeat its last action, 75 % of pm's against 15 % of pt's: the classifier learnt
    the padding and read AUC(0) = 0.74, t_pm = 0.77."""
    def chunks(n_episodes, length, seed):
        rng = np.random.default_rng(seed)
        n = n_episodes * length
        return make_chunks(Frames(rng.normal(size=(n, 3)).astype(np.float32), np.zeros((n, 0), np.float32),
                                  np.repeat(np.arange(n_episodes), length), np.tile(np.arange(length), n_episodes)), 16)

    pt, pm = chunks(40, 100, 1), chunks(60, 20, 2)
    res = diagnose_pm(pt, pm, seed=0, n_flow_times=12, n_bootstrap=50)
    # never above chance by more than the noise of 60 pm episodes of 5 overlapping chunks each (0.24
    # above it with the padding). Below chance is cross-fitting's own bias under the null (pt's held-out
    # episodes are the complement of its training ones, about pt's mean): 0.41 at t = 0 over all 5
    # folds, 0.27 over the one whose classifier beat chance on its validation episodes, the others'
    # left out. The monotone fit reads it as chance.
    assert res.t_pm == 0.0 and res.auc.max() - 0.5 < 0.12, (res.auc, res.ci_low, res.ci_high)
    assert res.learned == [[False, False, False, True, False]]
    assert res.warnings == ["4 of the 5 folds' classifiers never beat chance on their validation episodes (loss ≥ "
                            "ln 2): AUC(t) reads only the 12 pm and 8 pt episodes the other 1 held out"]
    assert res.n_episodes["pm_test"] == 60 and res.n_episodes["pt_test"] == 40  # held out, if not all read
    assert res.n_chunks == {"pt": 40 * 85, "pm": 60 * 5}  # each episode's chunks of 16 steps inside it
    with pytest.raises(ValueError, match="no pm chunk of 16 steps lies inside one episode: its episodes are shorter"):
        diagnose_pm(pt, chunks(10, 12, 3))


def test_the_episode_ids_a_lab_numbers_its_sources_by_do_not_change_the_answer():
    """Episode ids are labels: pm numbered -200..-1 (a lab's own arrays) reads what 0..199 does.
    Shifted by pt's largest id + 1 alone they landed on pt's ids, and the held-out pt episodes that
    shared an id with a pm one counted as pm: AUC(0) 0.87 read 0.79."""
    pt = gaussian_chunks(200, 20, 4, 2, 1.0, seed=1)
    pm = gaussian_chunks(200, 20, 4, 2, 1.5, seed=2)
    negative = Chunks(pm.frames, pm.start, pm.length, pm.horizon, pm.context, pm.episode - 200)
    a, b = (diagnose_pm(pt, x, seed=0, steps=200, n_flow_times=6, n_bootstrap=20) for x in (pm, negative))
    np.testing.assert_array_equal(a.auc, b.auc)
    assert a.t_pm == b.t_pm and a.auc[0] > 0.8


def test_bad_inputs_are_refused():
    a = gaussian_chunks(4, 5, 2, 2, 1.0, seed=0)
    with pytest.raises(ValueError, match="same horizon"):
        diagnose_pm(a, gaussian_chunks(4, 5, 3, 2, 1.0, seed=0))
    with pytest.raises(ValueError, match="at least 2"):
        diagnose_pm(a, Chunks.from_arrays(np.zeros((5, 2, 2)), episode=np.zeros(5)))
    # n_flow_times=0 or 1 answered t_pm = 1; steps=0 was torch's "Expected positive integer
    # total_steps", n_bootstrap=0 numpy's "need at least one array to stack"
    b = gaussian_chunks(4, 5, 2, 2, 2.0, seed=1)
    for bad, says in (({"n_flow_times": 1}, "n_flow_times must be a whole number, at least 2, got 1"),
                      ({"n_flow_times": 0}, "n_flow_times must be a whole number, at least 2, got 0"),
                      ({"steps": 0}, "steps must be a whole number, at least 1, got 0"),
                      ({"n_bootstrap": 0}, "n_bootstrap must be a whole number, at least 1, got 0"),
                      ({"steps": 2.5}, "steps must be a whole number, at least 1, got 2.5"),
                      ({"test_fraction": 1.0}, r"test_fraction must be a number in \(0, 1\), got 1.0"),
                      ({"lr": float("nan")}, r"lr must be a number in \(0, inf\), got nan")):
        with pytest.raises(ValueError, match=says):
            diagnose_pm(a, b, **bad)


def test_pm_on_a_scale_that_overflows_the_classifier_is_refused_with_the_reason():
    """pm recorded at 1e20 pt's scale (normalised by pt's statistics) makes every validation loss
    NaN: no weights were ever kept and load_state_dict(None) raised a TypeError, which the worker
    retried three times and showed as a traceback."""
    pt = gaussian_chunks(20, 10, 2, 2, 1.0, seed=5)
    pm = gaussian_chunks(20, 10, 2, 2, 1.0, seed=6)
    huge = Chunks.from_arrays(pm.actions * 1e20, pm.context, pm.episode)
    with pytest.raises(Diverged, match=r"validation loss is nan at step 0 of 50: pm's actions, normalised by "
                                       r"pt's statistics, overflow it"):
        diagnose_pm(pt, huge, seed=0, steps=50, n_bootstrap=10)


def test_a_classifier_that_never_beat_chance_says_so():
    # a classifier left (nearly) untrained reads "chance everywhere", t_pm = 0: that must not pass
    # silently for "pm matches pt", even when the sources really do differ
    pt = gaussian_chunks(20, 10, 2, 2, 1.0, seed=7)
    pm = gaussian_chunks(20, 10, 2, 2, 2.0, seed=8)
    res = diagnose_pm(pt, pm, seed=0, n_bootstrap=20, steps=1)
    assert any("never beat chance" in w for w in res.warnings)
    assert not diagnose_pm(pt, pm, seed=0, n_bootstrap=20).warnings


def test_the_monotone_fit_never_reads_a_curve_below_chance_as_separable():
    t = np.linspace(0.0, 1.0, 6)
    # held-out episodes ranked the wrong way round, rising to chance: pooled flat at 0.38, which is farther
    # than σ from chance everywhere, it read t_pm = 1 (pm admitted nowhere); below chance is chance
    wrong_way = np.array([0.17, 0.3, 0.45, 0.5, 0.5, 0.5])
    assert fitted(wrong_way, "monotone").tolist() == [0.5] * 6
    assert first_within(t, np.abs(fitted(wrong_way, "monotone") - 0.5), 0.05) == 0.0
    # a fit that falls from 0.6 to 0.4 between grid points crosses chance there, where no grid point was
    # within σ of it
    jump = np.array([0.9, 0.75, 0.6, 0.4, 0.4, 0.4])
    assert first_within(t, np.abs(fitted(jump, "monotone") - 0.5), 0.05) == pytest.approx(0.4 + 0.5 * 0.2)
    assert first_within(t, np.abs(jump - 0.5), 0.05) is None  # the raw curve, read as it is
    # a curve at or above chance is fitted as before
    np.testing.assert_allclose(fitted(np.array([0.9, 0.7, 0.8, 0.6, 0.5, 0.52]), "monotone"),
                               [0.9, 0.75, 0.75, 0.6, 0.51, 0.51])


def test_a_held_out_auc_above_chance_at_no_flow_time_says_t_pm_may_be_noise():
    # pm far noisier than pt, but 1 held-out pm episode beside 2 pt ones: the permutation test cannot tell
    # that labelling from the other two, and the bootstrap over that one episode gave a narrow interval
    pt = gaussian_chunks(8, 10, 2, 2, 1.0, seed=7)
    pm = gaussian_chunks(4, 10, 2, 2, 3.0, seed=8)
    res = diagnose_pm(pt, pm, seed=0, n_bootstrap=200, steps=300, folds=1)
    assert res.t_pm > 0.5 and res.p_global > 0.05 and res.t_pm_ci[1] - res.t_pm_ci[0] < 0.5
    assert res.warnings == [f"the held-out AUC is not significantly above chance at any flow time (smallest "
                            f"permutation p-value {res.p_value.min():.2g}, {res.p_global:.2g} adjusted for the 24 "
                            "flow times read, over 1 held-out pm episode against 2 pt ones): they do not show pm to "
                            f"differ from pt, so t_pm = {res.t_pm:.2f} may be noise; more episodes of both tell"]
    # with 10 permutations no p-value can come under 0.05, so none is held against it
    assert not diagnose_pm(pt, pm, seed=0, n_bootstrap=10, steps=300, folds=1).warnings
    # the same law with 6 held-out episodes of each: significant, no warning
    pt, pm = gaussian_chunks(20, 10, 2, 2, 1.0, seed=7), gaussian_chunks(20, 10, 2, 2, 2.0, seed=8)
    res = diagnose_pm(pt, pm, seed=0, n_bootstrap=200, steps=300, folds=1)
    assert res.p_global < 0.05 and not res.warnings


def test_cross_fitting_holds_every_episode_out_once_and_finds_what_one_split_could_not(capsys):
    # the data above, whose one split held out 1 pm and 2 pt episodes: in 4 folds (pm has 4 episodes)
    # all 12 are held out, once each, and the permutation test over them finds pm off chance. One
    # fold's classifier never beat chance on its validation part (1 pm episode of its 3): AUC(t)
    # reads the other folds' 9
    pt = gaussian_chunks(8, 10, 2, 2, 1.0, seed=7)
    pm = gaussian_chunks(4, 10, 2, 2, 3.0, seed=8)
    res = diagnose_pm(pt, pm, seed=0, n_bootstrap=200, steps=300, folds=5, progress=True)
    assert res.folds == 4 and res.n_episodes == {"pt_train": 6, "pt_test": 8, "pm_train": 3, "pm_test": 4}
    assert sorted(res.learned[0]) == [False, True, True, True]
    # each classifier's own curve is kept, over the 1 pm and 2 pt episodes it held out; every fold holds
    # as many scores of each source, so AUC(t) is the mean of the three that beat chance
    assert sorted(e for eps in res.held_out_pm[0] for e in eps) == [0, 1, 2, 3] and res.auc_folds.shape == (1, 4, 24)
    np.testing.assert_allclose(res.auc, res.auc_folds[0][res.learned[0]].mean(0), rtol=0, atol=1e-12)
    assert res.p_global < 0.05 and res.auc[0] > 0.8 and not res.warnings, (res.p_value, res.warnings)
    assert "fold 1/4: classifier step 0/300" in capsys.readouterr().err
    # the same classifiers, every one counted (as before the rule): AUC(t) is the mean of all four
    every = diagnose_pm(pt, pm, seed=0, n_bootstrap=200, steps=300, folds=5, leave_out_unlearned=False)
    assert every.learned == res.learned
    np.testing.assert_allclose(every.auc_folds, res.auc_folds, rtol=0, atol=1e-12)
    np.testing.assert_allclose(every.auc, res.auc_folds[0].mean(0), rtol=0, atol=1e-12)
    # the exact answer (pt N(0, 1), pm N(0, 9), chunks of 2 steps × 2 dims)
    t_exact = exact_t_pm(exact_auc_variance(GRID_FINE, 3.0, 4))
    assert abs(res.t_pm - t_exact) < 0.1, (res.t_pm, t_exact)
    # pm barely noisier, and 4 episodes of it: off chance nowhere, which the warning says of the 10
    # episodes the 3 classifiers that beat chance held out
    res = diagnose_pm(gaussian_chunks(10, 10, 2, 2, 1.0, seed=7), gaussian_chunks(4, 10, 2, 2, 1.15, seed=8), seed=0,
                      n_bootstrap=200, steps=300)
    assert res.p_global > 0.05 and res.t_pm > 0 and res.learned == [[True, False, True, True]]
    assert (f"(smallest permutation p-value {res.p_value.min():.2g}, {res.p_global:.2g} adjusted for the 24 flow "
            "times read, over 3 pm episodes against 7 pt ones, each held "
            f"out once in 4 folds (those of the 3 classifiers of 4 that beat chance)): they do not show pm to differ "
            "from pt") in res.warnings[0], res.warnings
    with pytest.raises(ValueError, match=r"pm has 3 episode\(s\); 2 folds need at least 4, so that each fold holds "
                                         r"one out and trains on 2 or more \(fewer folds, or folds=1\)"):
        diagnose_pm(pt, gaussian_chunks(3, 10, 2, 2, 3.0, seed=8), folds=2, steps=10, n_bootstrap=10)
    with pytest.raises(ValueError, match="folds must be a whole number, at least 1, got 0"):
        diagnose_pm(pt, pm, folds=0)


def test_cross_fitted_auc_matches_the_closed_form():
    pt = gaussian_chunks(100, 20, 4, 2, 1.0, seed=1)
    pm = gaussian_chunks(100, 20, 4, 2, 1.5, seed=2)
    res = diagnose_pm(pt, pm, seed=0, folds=3, n_flow_times=12, n_bootstrap=100)
    exact = exact_auc_variance(res.t, 1.5, 8)
    assert np.abs(res.auc - exact).max() < 0.05, list(zip(res.t.round(2), res.auc.round(3), exact.round(3)))
    assert abs(res.t_pm - exact_t_pm(exact_auc_variance(GRID_FINE, 1.5, 8))) < 0.05
    assert res.n_episodes["pm_test"] == 100 and res.t_pm_ci[0] <= res.t_pm <= res.t_pm_ci[1]


def test_pm_on_another_scale_is_named_as_a_units_or_frame_mistake():
    pt = gaussian_chunks(30, 10, 2, 3, 1.0, seed=9)
    imprecise = gaussian_chunks(30, 10, 2, 3, 1.5, seed=10)  # noisier: what pm is
    res = diagnose_pm(pt, imprecise, seed=0, n_bootstrap=20, steps=200)
    assert not any("another scale" in w for w in res.warnings)
    mm = imprecise.with_frames(imprecise.frames * np.array([1000.0, 1.0, 1.0], np.float32))  # dim 0 in mm
    mm = mm.with_frames(mm.frames + np.array([0.0, 0.0, 25.0], np.float32))  # dim 2 in another frame
    res = diagnose_pm(pt, mm, seed=0, n_bootstrap=20, steps=200)
    [said] = [w for w in res.warnings if "another scale" in w]
    assert re.match(r"pm's raw action dimension\(s\) 0 \(spread ×1\.\d+e\+03, mean [\d.]+ pt standard deviations "
                    r"away\), 2 \(spread ×1\.\d+, mean 2\d\.\d pt standard deviations away\) are on another scale "
                    r"than pt's: check that both sources record the action in the same units and frame", said), said
    assert res.t_pm > 0.9


def test_a_t_pm_that_its_held_out_episodes_cannot_place_says_so(capsys):
    # each episode its own offset, small spread within: the evidence is a handful of held-out
    # episodes, and the bootstrap over them leaves t_pm anywhere on the axis (as 10 sim pm
    # episodes in `e4p demo` gave [0, 1] with no word of it)
    pt = gaussian_chunks(30, 10, 2, 2, 0.1, seed=1, offset_scale=1.0)
    pm = gaussian_chunks(10, 10, 2, 2, 0.1, seed=2, offset_scale=1.5)
    res = diagnose_pm(pt, pm, seed=0, n_bootstrap=50, steps=200, progress=True)
    lo, hi = res.t_pm_ci
    assert hi - lo >= 0.5
    bar = capsys.readouterr().err  # progress=True: a bar that ends on the answer
    assert "diagnose_pm: 100%" in bar and f"t_pm = {res.t_pm:.4f} [{lo:.4f}, {hi:.4f}]" in bar, bar
    assert res.n_episodes["pm_test"] == 10 and res.n_episodes["pt_test"] == 30  # all, in 5 folds
    # of which AUC(t) reads those whose fold's classifier beat chance on its validation episodes
    assert res.learned == [[False, True, True, False, False]]
    assert any(f"interval [{lo:.2f}, {hi:.2f}]" in w and "4 pm episodes against 12 pt ones, each held out once in "
               "5 folds (those of the 2 classifiers of 5 that beat chance), do not place it; more episodes of both "
               "narrow it" in w for w in res.warnings), res.warnings
    # one held-out split says which episodes it held out, and what would use them all
    one = diagnose_pm(pt, pm, seed=0, n_bootstrap=50, steps=200, folds=1)
    assert any("3 held-out pm episodes against 9 pt ones do not place it; more episodes of both narrow it, as does "
               "holding out every episode once (folds=5)" in w for w in one.warnings), one.warnings
    # what a notebook shows of the result: the boundary, its interval and every warning, not the arrays
    shown = repr(res)
    assert shown.startswith(f"SeparabilityResult(t_pm={res.t_pm:.3f} [{lo:.3f}, {hi:.3f}], sigma=0.05, 24 flow "
                            f"times, AUC {res.auc[0]:.3f} at t=0.000"), shown
    assert shown.count("\n  warning: ") == len(res.warnings) and all(w in shown for w in res.warnings)


def test_the_classifier_validation_draw_is_capped_as_the_held_out_set(monkeypatch):
    # the validation draw is held noised for the whole training: uncapped, 15 % of the training
    # chunks at H times their frames' size was what a large dataset's job held
    seen = {}
    train_on = TimeConditionedClassifier.train_on

    def spy(self, X0, X1, fit0, fit1, val0, val1, **kw):
        seen["val"], seen["fit"] = (len(val0), len(val1)), (set(fit0.tolist()), set(fit1.tolist()))
        seen["val_idx"] = (set(val0.tolist()), set(val1.tolist()))
        return train_on(self, X0, X1, fit0, fit1, val0, val1, **kw)

    monkeypatch.setattr(TimeConditionedClassifier, "train_on", spy)
    pt, pm = gaussian_chunks(60, 40, 2, 2, 1.0, seed=1), gaussian_chunks(60, 40, 2, 2, 1.3, seed=2)
    diagnose_pm(pt, pm, max_eval_chunks=100, steps=20, n_bootstrap=5, n_flow_times=4)
    assert seen["val"] == (50, 50)
    assert not seen["val_idx"][0] & seen["fit"][0] and not seen["val_idx"][1] & seen["fit"][1]


def test_repeats_average_the_curves_of_fresh_folds_and_classifiers():
    # the data above, whose 5 folds could not place t_pm: there the classifiers' training moves it most
    pt = gaussian_chunks(30, 10, 2, 2, 0.1, seed=1, offset_scale=1.0)
    pm = gaussian_chunks(10, 10, 2, 2, 0.1, seed=2, offset_scale=1.5)
    one = diagnose_pm(pt, pm, seed=1, n_bootstrap=50, steps=200)
    said = []
    three = diagnose_pm(pt, pm, seed=1, n_bootstrap=50, steps=200, repeats=3,
                        progress=lambda f, m: said.append((f, m)))
    # the first repeat is the one-repeat run itself (its folds, classifiers and noise), then two fresh draws
    assert one.repeats == 1 and one.t_pm_repeats == [one.t_pm] and np.array_equal(one.auc_repeats, [one.auc])
    assert np.array_equal(three.auc_repeats[0], one.auc) and three.t_pm_repeats[0] == one.t_pm
    assert three.repeats == 3 and three.auc_repeats.shape == (3, 24) and len({*map(tuple, three.auc_repeats)}) == 3
    # t_pm and its p-values are the mean curve's; each repeat's reading is its own curve's
    np.testing.assert_allclose(three.auc, three.auc_repeats.mean(0), rtol=0, atol=1e-15)
    assert three.t_pm == first_within(three.t, np.abs(fitted(three.auc, "monotone") - 0.5), 0.05)
    for curve, t in zip(three.auc_repeats, three.t_pm_repeats):
        assert t == first_within(three.t, np.abs(fitted(curve, "monotone") - 0.5), 0.05)
    lo, hi = min(three.t_pm_repeats), max(three.t_pm_repeats)
    assert hi - lo >= 0.25 and (f"the 3 repeats' own curves read t_pm from {lo:.2f} to {hi:.2f}: one repeat alone "
                                f"would not place the boundary, and t_pm = {three.t_pm:.2f} is read off their mean "
                                "curve") in three.warnings[-1], three.warnings
    assert not any("repeats' own curves" in w for w in one.warnings)
    # 9 of the 15 classifiers never beat chance: AUC(t) reads the episodes the other 6 held out
    assert sum(map(sum, three.learned)) == 6 and three.learned[0] == one.learned[0]
    assert any("8 pm episodes against 22 pt ones, each held out once in 5 folds, over 3 repeats (those of the 6 "
               "classifiers of 15 that beat chance)" in w for w in three.warnings), three.warnings
    # progress names the repeat and fold of each classifier and rises through all 15 of them
    [last] = [f for f, m in said if m.startswith("repeat 3/3, fold 5/5: classifier step 200/200, validation loss")]
    assert last == pytest.approx(0.8 * 14.75 / 15) and said[-1][0] == 1.0
    assert all(b >= a for (a, _), (b, _) in zip(said, said[1:]))
    with pytest.raises(ValueError, match="repeats must be a whole number, at least 1, got 0"):
        diagnose_pm(pt, pm, repeats=0)


def test_pooling_leaves_out_the_classifiers_that_never_beat_chance():
    """Two folds of one repeat: fold 0's classifier ranks every pm chunk above every pt one (AUC 1),
    fold 1's the other way round (AUC 0), 2 pt and 2 pm episodes of 3 chunks each."""
    def fold(pt_ids, pm_ids, pm_high):
        g = np.repeat(np.r_[pt_ids, pm_ids], 3)
        label = np.repeat([0.0] * len(pt_ids) + [1.0] * len(pm_ids), 3)
        score = (label if pm_high else 1 - label) + 0.01 * np.arange(len(g))  # ties broken, order kept
        return np.broadcast_to(score, (4, 2, len(g))).astype(np.float32), g, label

    run = [fold([0, 1], [10, 11], True), fold([2, 3], [12, 13], False)]

    def pooled(learned, runs=(run,)):
        return _pool_held_out(list(runs), np.array(learned), 20, np.random.default_rng(0), lambda f, m: None)

    both = pooled([[True, True]])
    assert both.auc.tolist() == [0.5] * 4 and both.used.all()
    one = pooled([[True, False]])  # fold 1's classifier never learned: its episodes are left out
    assert one.auc.tolist() == [1.0] * 4 and one.boot.min() == 1.0  # resamples keep each fold's sources
    assert one.used.tolist() == [True, True, False, False, True, True, False, False]
    # none learned: everything counts, as before the rule
    assert pooled([[False, False]]).auc.tolist() == [0.5] * 4
    # a repeat none of whose classifiers learned is read over all its folds but left out of the mean
    two = pooled([[True, False], [False, False]], runs=(run, run))
    assert two.counted.tolist() == [True, False] and two.auc.tolist() == [1.0] * 4
    assert two.auc_repeats.tolist() == [[1.0] * 4, [0.5] * 4]
    # each classifier's own curve, whether it counts or not, and the (pm, pt) score pairs it compares:
    # 2 × 3 chunks × 2 noise draws of each source
    assert two.auc_folds.tolist() == [[[1.0] * 4, [0.0] * 4]] * 2 and two.fold_pairs.tolist() == [[144, 144]] * 2


def test_a_classifier_that_ranks_its_held_out_pm_the_other_way_round_from_the_rest_is_named():
    """Three folds of one repeat whose held-out AUC(t) is given: the classifier of fold 2 ranks pm below pt
    at flow times where the other two, pooled by their score pairs, rank it above."""
    def pooled(auc_folds, learned, pairs=(100, 100, 100)):
        auc_folds = np.asarray(auc_folds, float)[None]
        return _Pooled(auc=auc_folds[0].mean(0), auc_repeats=auc_folds.mean(1), boot=auc_folds[0], p_value=None,
                       p_global=0.01, counted=np.array([True]), kept=np.array([learned]), auc_folds=auc_folds,
                       fold_pairs=np.array([pairs], float), positive=None, used=None)

    curves = [[0.9, 0.8, 0.6, 0.5], [0.9, 0.1, 0.2, 0.5], [0.9, 0.6, 0.95, 0.5]]
    # fold 2 at flow time 1: its 0.1 against the others' 0.7, the widest gap (at flow time 2, 0.2 against 0.775)
    assert _disagreeing_fold(pooled(curves, [True] * 3), 0.05) == (0, 1, 1, pytest.approx(0.1), pytest.approx(0.7))
    # the others pooled by their pairs: fold 3's 400 against fold 1's 100 read 0.64 at flow time 1 and
    # 0.88 at 2, now the widest
    assert _disagreeing_fold(pooled(curves, [True] * 3, (100, 100, 400)), 0.05) == (
        0, 1, 2, pytest.approx(0.2), pytest.approx(0.88))
    # a fold left out (it never beat chance) neither disagrees nor counts among the others
    assert _disagreeing_fold(pooled(curves, [True, False, True]), 0.05) is None
    assert _disagreeing_fold(pooled(curves, [False, True, False]), 0.05) is None  # no others
    # within σ of chance is not the other way round, nor against others within σ of it
    assert _disagreeing_fold(pooled([[0.9, 0.46], [0.9, 0.9], [0.9, 0.9]], [True] * 3), 0.05) is None
    assert _disagreeing_fold(pooled([[0.5, 0.1], [0.5, 0.54], [0.5, 0.54]], [True] * 3), 0.05) is None


def test_a_fold_holding_out_the_pm_episode_unlike_the_rest_warns_that_the_classifiers_disagree():
    """pm is pt's N(0, 1) shifted by 1.5 along the first action dimension in 4 of its 5 episodes and by
    -1.5 in the fifth; 5 folds hold one pm episode out each. The classifier that held out the fifth
    learned "shifted up is pm" from the other four and scores it below pt."""
    rng = np.random.default_rng(5)
    pt = Chunks.from_arrays(rng.normal(0, 1, (200, 2, 2)), episode=np.repeat(np.arange(20), 10))
    a = rng.normal(0, 1, (50, 2, 2))
    a[:, :, 0] += np.repeat([1.5, 1.5, 1.5, 1.5, -1.5], 10)[:, None]
    res = diagnose_pm(pt, Chunks.from_arrays(a, episode=np.repeat(np.arange(5), 10)), seed=0, steps=300)
    [f] = [f for f, eps in enumerate(res.held_out_pm[0]) if eps == [4]]
    [said] = [w for w in res.warnings if w.startswith("the classifiers disagree")]
    k = int(np.argmin(np.abs(res.t - float(re.search(r"below pt at t = ([\d.]+)", said).group(1)))))
    others = [c for g, c in enumerate(res.auc_folds[0]) if g != f and res.learned[0][g]]
    assert res.learned[0][f] and res.auc_folds[0][f][k] < 0.4 and min(c[k] for c in others) > 0.6, said
    assert said.startswith(f"the classifiers disagree: fold {f + 1}'s ranks its held-out pm episodes below pt at "
                           f"t = {res.t[k]:.2f} (AUC {res.auc_folds[0][f][k]:.2f}) where the other classifiers that "
                           "count read "), said
    assert res.p_global < 0.05 and f"t_pm = {res.t_pm:.2f} pools it" in said
    # the same shift in all five: every fold scores its pm episode above pt, and none disagrees
    a[40:, :, 0] += 3.0
    res = diagnose_pm(pt, Chunks.from_arrays(a, episode=np.repeat(np.arange(5), 10)), seed=0, steps=300)
    assert not any(w.startswith("the classifiers disagree") for w in res.warnings), res.warnings


def test_the_permutation_test_counts_only_auc_above_chance():
    """One split of 2 pt and 2 pm episodes: of the 6 equally likely ways to label 2 of 4 episodes pm,
    only the true one ranks both pm episodes first, so a classifier that does (AUC 1) has p-value 1/6
    exactly, in the limit of many permutations. One that ranks them last (AUC 0) has learned nothing
    that tells pm from pt, and every labelling's AUC is at least its own: p = 1 (a two-sided test gave
    it 1/3, as likely as AUC 1 under the null)."""
    g = np.repeat([0, 1, 10, 11], 3)
    label = np.repeat([0.0, 0.0, 1.0, 1.0], 3)

    def p_value(score):
        scores = np.broadcast_to(score + 0.01 * np.arange(len(g)), (2, 2, len(g))).astype(np.float32)
        n = 3000
        res = _pool_held_out([[(scores, g, label)]], np.array([[True]]), n, np.random.default_rng(0),
                             lambda f, m: None)
        return res.auc, res.p_value, n

    auc, p, n = p_value(label)
    assert auc.tolist() == [1.0, 1.0]
    assert np.abs(p - 1 / 6).max() < 4 * np.sqrt(1 / 6 * 5 / 6 / n), p
    auc, p, n = p_value(1 - label)
    assert auc.tolist() == [0.0, 0.0] and p.tolist() == [1.0, 1.0]


def test_repeated_cross_fitting_matches_the_closed_form():
    # the exact case of test_cross_fitted_auc_matches_the_closed_form, fewer episodes: the mean of two
    # repeats' curves is still the held-out AUC, and the interval over both holds the exact t_pm
    pt = gaussian_chunks(40, 20, 4, 2, 1.0, seed=1)
    pm = gaussian_chunks(40, 20, 4, 2, 1.5, seed=2)
    res = diagnose_pm(pt, pm, seed=0, folds=3, repeats=2, n_flow_times=12, n_bootstrap=100, steps=400)
    exact = exact_auc_variance(res.t, 1.5, 8)
    assert np.abs(res.auc - exact).max() < 0.05, list(zip(res.t.round(2), res.auc.round(3), exact.round(3)))
    t_exact = exact_t_pm(exact_auc_variance(GRID_FINE, 1.5, 8))
    assert abs(res.t_pm - t_exact) < 0.05 and res.t_pm_ci[0] <= t_exact <= res.t_pm_ci[1], (res.t_pm, res.t_pm_ci)
    assert res.n_episodes["pm_test"] == 40 and res.p_value[0] < 0.01
    # every episode of a source drawn from one law: each of the 6 classifiers' own curve, over its 13 or
    # 14 held-out episodes of each source, is the closed form too, and none disagrees with the others
    assert np.abs(res.auc_folds - exact).max() < 0.1 and not res.warnings, res.warnings
