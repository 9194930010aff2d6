"""Cost of the two offline diagnostics, and what they replace.

Prints wall time of `diagnose_pm` (24 flow times, 200 bootstrap resamples) and
of the reliance probe (256 chunks, 5 partner maps, 24 flow times) on chunks of
H=50, d=14 for 1k, 10k and 100k chunks per source, and the cost of both as a
ratio to the boundary sweep they replace: one training run per candidate
boundary at the paper's 5 candidates, for each of the two boundaries.

With --fit-accuracy it instead measures, on the exact Gaussian cases, how far
t_pm read off the raw AUC curve and off its monotone fit land from the closed
form (the choice of `diagnose_pm`'s default); with --few-episodes, how one held-out split and
cross-fitting (`folds`) place t_pm from as few episodes as `e4p demo` has; with --demo-data, the
same on the demo's own simulated data; with --imprecision, how t_pm of the paper study's pm varies
with its imprecision and with diagnose_pm's seed, at one repeat or (--repeats) several averaged;
with --left-out, what leaving out the classifiers that never beat chance does to t_pm on exact
Gaussian cases from 10 pm episodes, each seed read with the rule and without it; with --p-values,
how often the permutation test finds pm above chance, where pm and pt share one law and where not;
with --disagreement, each classifier's own held-out AUC(t) on the paper study's pm, where its held-out
pm episodes lie, and how often diagnose_pm warns that its classifiers disagree, there and on exact
Gaussian cases whose episodes share one law.

    .venv/bin/python bench/diagnose.py [--sizes 1000 10000 100000] [--train-steps 10000] [--quick]
    .venv/bin/python bench/diagnose.py --fit-accuracy [--seeds 5] [--folds 5]
    .venv/bin/python bench/diagnose.py --few-episodes [--seeds 5]
    .venv/bin/python bench/diagnose.py --demo-data [--seeds 6]
    .venv/bin/python bench/diagnose.py --imprecision [--seeds 5] [--repeats 1] [--cases control 0.5 1 2 4]
    .venv/bin/python bench/diagnose.py --left-out [--seeds 6]
    .venv/bin/python bench/diagnose.py --p-values [--seeds 20] [--sigmas 1 1.2 1.5]
    .venv/bin/python bench/diagnose.py --disagreement [--seeds 4] [--cases control 0.5 1 2 4]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from scipy import stats

import common  # noqa: F401  (puts the repository on sys.path)
from e4p.admission import AdmissionWindows
from e4p.data import Chunks
from e4p.policy import FlowPolicy, PolicyConfig
from e4p.reliance import diagnose_tm
from e4p.separability import diagnose_pm
from e4p.train import TrainConfig, train_policy

H, D = 50, 14


def chunks(n: int, scale: float, seed: int, per_episode: int = 100) -> Chunks:
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((n, H, D), dtype=np.float32) * scale
    c = rng.standard_normal((n, 8), dtype=np.float32)
    return Chunks.from_arrays(a, c, np.arange(n) // per_episode)


def cost(sizes: list[int], train_steps: int, folds: int) -> None:
    torch.manual_seed(0)
    policy = FlowPolicy(PolicyConfig(horizon=H, action_dim=D, context_dim=8)).eval()
    print(f"chunks H={H}, d={D}; {torch.get_num_threads()} torch threads; diagnose_pm folds={folds}")
    print(f"{'chunks/source':>13} {'t_pm s':>8} {'probe s':>8}")
    rows = []
    for n in sizes:
        pt, pm = chunks(n, 1.0, 1), chunks(n, 1.3, 2)
        t0 = time.perf_counter()
        diagnose_pm(pt, pm, n_flow_times=24, n_bootstrap=200, folds=folds)
        t_pm = time.perf_counter() - t0
        t0 = time.perf_counter()
        diagnose_tm(policy.velocity, pt, n_chunks=256, n_partner_maps=5, n_flow_times=24)
        t_probe = time.perf_counter() - t0
        rows.append((n, t_pm, t_probe))
        print(f"{n:>13} {t_pm:>8.1f} {t_probe:>8.1f}")
    # the sweep: a training run of the built-in policy per candidate boundary
    pt = chunks(min(sizes[-1], 20000), 1.0, 3)
    probe_steps = 200
    t0 = time.perf_counter()
    train_policy({"pt": pt}, AdmissionWindows.native(["pt"]), config=TrainConfig(steps=probe_steps, log_every=100))
    per_step = (time.perf_counter() - t0) / probe_steps
    run = per_step * train_steps
    sweep = 2 * 5 * run
    print(f"one training run of the built-in policy: {train_steps} steps x {per_step * 1000:.1f} ms = {run:.0f} s; "
          f"a 5-candidate sweep of both boundaries = 10 runs = {sweep:.0f} s")
    for n, t_pm, t_probe in rows:
        print(f"  {n:>7} chunks: diagnostics {t_pm + t_probe:.1f} s = {(t_pm + t_probe) / sweep:.4f} of the sweep "
              f"({sweep / (t_pm + t_probe):.0f}x cheaper)")
    print("goals: t_pm at 100k chunks < 120 s; probe at 256 chunks < 30 s. (For a VLA the sweep's runs take "
          "GPU-hours each, so the real ratio is far smaller still.)")


def exact_t_pm(s1: float, s2: float, dof: int, sigma: float = 0.05) -> float:
    """t_pm of pt ~ N(0, s1²) against pm ~ N(0, s2²) in `dof` dimensions: AUC(t) = P(F(dof, dof) > v1/v2)."""
    grid = np.linspace(0, 1, 200001)
    v1 = grid**2 + (1 - grid) ** 2
    v2 = grid**2 + (1 - grid) ** 2 * (s2 / s1) ** 2
    return float(grid[np.argmax(np.abs(stats.f.sf(v1 / v2, dof, dof) - 0.5) <= sigma)])


def fit_accuracy(seeds: int, folds: int) -> None:
    cases = [(1.0, 1.5, 4, 2), (0.5, 1.0, 2, 2), (2.0, 2.6, 8, 2), (1.0, 1.2, 8, 2)]
    err = {"raw": [], "monotone": []}
    print(f"diagnose_pm folds={folds}")
    print(f"{'case (s1, s2, H, d)':>20} {'exact':>7} {'raw':>14} {'monotone':>14}")
    for s1, s2, h, d in cases:
        exact = exact_t_pm(s1, s2, h * d)
        raw, mono = [], []
        for seed in range(seeds):
            rng = np.random.default_rng(100 + seed)
            pt = Chunks.from_arrays(rng.normal(0, s1, (4000, h, d)), episode=np.repeat(np.arange(200), 20))
            pm = Chunks.from_arrays(rng.normal(0, s2, (4000, h, d)), episode=np.repeat(np.arange(200), 20))
            r = diagnose_pm(pt, pm, seed=seed, n_bootstrap=20, folds=folds)
            raw.append(abs(r.t_pm_raw - exact))
            mono.append(abs(r.t_pm_monotone - exact))
        err["raw"] += raw
        err["monotone"] += mono
        print(f"{str((s1, s2, h, d)):>20} {exact:>7.3f} {np.mean(raw):>8.4f}±{np.std(raw):.3f} "
              f"{np.mean(mono):>8.4f}±{np.std(mono):.3f}")
    print(f"mean |t_pm - exact| over {len(err['raw'])} runs: raw {np.mean(err['raw']):.4f}, "
          f"monotone {np.mean(err['monotone']):.4f}; max: raw {np.max(err['raw']):.4f}, "
          f"monotone {np.max(err['monotone']):.4f}")


def few_episodes_data(sd: float, seed: int) -> tuple[Chunks, Chunks]:
    """As few episodes as `e4p demo` has, of independent Gaussian chunks (H=4, d=2): pt 30 episodes of
    N(0, 1), pm 10 of N(0, sd²), 20 chunks each; `seed` draws them."""
    rng = np.random.default_rng(300 + seed)
    pt = Chunks.from_arrays(rng.normal(0, 1.0, (600, 4, 2)), episode=np.repeat(np.arange(30), 20))
    pm = Chunks.from_arrays(rng.normal(0, sd, (200, 4, 2)), episode=np.repeat(np.arange(10), 20))
    return pt, pm


def few_episodes(seeds: int, folds: list[int]) -> None:
    """The exact Gaussian case (1.0, 1.5, 4, 2) from as few episodes as `e4p demo` has: 30 pt, 10 pm,
    20 chunks each. How far t_pm lands from the closed form, how often its interval holds it, how
    wide the interval is, and how often the permutation test finds pm off chance at some t."""
    exact = exact_t_pm(1.0, 1.5, 8)
    print(f"pt 30 episodes, pm 10, 20 chunks each, N(0, 1) against N(0, 1.5²), H=4, d=2; exact t_pm {exact:.3f}; "
          f"{seeds} seeds")
    print(f"{'folds':>5} {'|t_pm - exact|':>16} {'max':>6} {'interval holds it':>18} {'width':>6} "
          f"{'p < 0.05 (adjusted)':>19} {'s/run':>6}")
    for k in folds:
        err, held, width, found, took = [], [], [], [], []
        for seed in range(seeds):
            pt, pm = few_episodes_data(1.5, seed)
            t0 = time.perf_counter()
            r = diagnose_pm(pt, pm, seed=seed, folds=k)
            took.append(time.perf_counter() - t0)
            lo, hi = r.t_pm_ci
            err.append(abs(r.t_pm - exact))
            held.append(lo <= exact <= hi)
            width.append(hi - lo)
            found.append(r.p_global < 0.05)
        print(f"{k:>5} {np.mean(err):>9.3f}±{np.std(err):.3f} {np.max(err):>6.3f} {np.mean(held):>18.0%} "
              f"{np.mean(width):>6.3f} {np.mean(found):>19.0%} {np.mean(took):>6.1f}")


def left_out(seeds: int) -> None:
    """`few_episodes_data` (30 pt, 10 pm episodes of 20 chunks, H=4, d=2) with pm N(0, σ²) against pt
    N(0, 1) at σ = 1 (identical: exact t_pm 0), 1.2 and 1.5: t_pm with the classifiers that never beat
    chance left out (diagnose_pm's rule since session 33) and with every classifier counted (as
    before it: `leave_out_unlearned=False`)."""
    print(f"pt 30 episodes, pm 10, 20 chunks each, H=4, d=2, 5 folds, one repeat; {seeds} seeds")
    print(f"{'pm σ':>5} {'exact':>6} {'classifiers':>12} {'|t_pm - exact|':>15} {'sd':>6} "
          f"{'interval holds it':>18} {'p < 0.05 (adjusted)':>19} {'left out of 5':>14}")
    for sd in (1.0, 1.2, 1.5):
        exact = 0.0 if sd == 1.0 else exact_t_pm(1.0, sd, 8)
        for name, leave_out in (("all", False), ("learned only", True)):
            v = []
            for seed in range(seeds):
                pt, pm = few_episodes_data(sd, seed)
                r = diagnose_pm(pt, pm, seed=seed, leave_out_unlearned=leave_out)
                lo, hi = r.t_pm_ci
                left = never_learned(r) if leave_out else 0
                v.append((r.t_pm, lo <= exact <= hi, r.p_global < 0.05, left))
                print(f"  σ {sd:g}, {name}, seed {seed}: t_pm {r.t_pm:.3f} [{lo:.3f}, {hi:.3f}], p "
                      f"{r.p_global:.3f} (adjusted for the grid), {left} of 5 classifiers left out", flush=True)
            v = np.array(v, float)
            print(f"{sd:>5g} {exact:>6.3f} {name:>12} {np.mean(np.abs(v[:, 0] - exact)):>15.3f} {v[:, 0].std():>6.3f} "
                  f"{v[:, 1].mean():>18.0%} {v[:, 2].mean():>19.0%} {v[:, 3].mean():>14.1f}", flush=True)


def p_values(seeds: int, sigmas: list[float]) -> None:
    """`few_episodes_data` (30 pt, 10 pm episodes of 20 chunks, H=4, d=2) with pm N(0, σ²) against pt
    N(0, 1): how often the permutation test finds pm above chance at a given flow time, at some flow
    time (the smallest p-value), and at some flow time adjusted for the grid (what decides diagnose_pm's
    "not significantly above chance" warning since session 34). At σ = 1 pm is drawn from pt's own law,
    AUC(t) is 0.5 everywhere and every finding is a false alarm; at σ > 1 every miss is one."""
    print(f"pt 30 episodes, pm 10, 20 chunks each, H=4, d=2; 5 folds, one repeat; {seeds} seeds")
    for sd in sigmas:
        v = []
        for seed in range(seeds):
            pt, pm = few_episodes_data(sd, seed)
            r = diagnose_pm(pt, pm, seed=seed)
            v.append(((r.p_value < 0.05).mean(), r.p_value.min() < 0.05, r.p_global < 0.05, r.auc.min(), r.auc.max(),
                      r.t_pm, any("not significantly" in w for w in r.warnings)))
            print(f"  σ {sd:g}, seed {seed}: smallest p {r.p_value.min():.3f} (at t = {r.t[np.argmin(r.p_value)]:.2f}, "
                  f"AUC {r.auc[np.argmin(r.p_value)]:.3f}), {r.p_global:.3f} adjusted for the grid; AUC "
                  f"{r.auc.min():.3f} to {r.auc.max():.3f}, t_pm {r.t_pm:.3f}, {never_learned(r)} of 5 classifiers "
                  "left out", flush=True)
        v = np.array(v, float)
        exact = 0.0 if sd == 1.0 else exact_t_pm(1.0, sd, 8)
        print(f"σ {sd:g} ({'false alarms' if sd == 1.0 else 'detections'}; level 5%): p < 0.05 at a given flow time "
              f"in {v[:, 0].mean():.1%}, somewhere in {v[:, 1].mean():.0%} of seeds, adjusted for the grid in "
              f"{v[:, 2].mean():.0%}; the warning of none in {v[:, 6].mean():.0%}; held-out AUC from "
              f"{v[:, 3].mean():.3f} to {v[:, 4].mean():.3f} on average; t_pm mean {v[:, 5].mean():.3f} (exact "
              f"{exact:.3f})", flush=True)


def never_learned(r) -> int:
    """How many of a diagnose_pm result's classifiers never beat chance (and so did not count)."""
    return sum(not x for row in r.learned for x in row)


def reading(r) -> str:
    """One diagnose_pm result as --demo-data and --imprecision print it."""
    each = "" if r.repeats == 1 else f", repeats read {' '.join(f'{v:.3f}' for v in r.t_pm_repeats)}"
    left = never_learned(r)
    out = f", {left} of {r.repeats * r.folds} classifiers never beat chance" if left else ""
    return (f"t_pm {r.t_pm:.3f} [{r.t_pm_ci[0]:.3f}, {r.t_pm_ci[1]:.3f}], smallest p {r.p_value.min():.3f} "
            f"({r.p_global:.3f} adjusted for the grid)"
            f"{each}{out}" + (", the classifiers disagree" if disagree(r) else ""))


def disagree(r) -> bool:
    """Whether a diagnose_pm result warns that its classifiers disagree."""
    return any(w.startswith("the classifiers disagree") for w in r.warnings)


def demo_data(seeds: int, folds: list[int]) -> None:
    """t_pm from `e4p demo`'s own data (30 pt episodes of the narrow conditions, 10 pm of the full;
    the demo's `--seed s` generates them with seed s + 1, and its diagnosis runs with seed 0)."""
    from e4p.data import make_chunks
    from e4p.sim import get_task
    from e4p.sim.experts import demonstrations
    from e4p.sim.generate import DEFAULT_TASK, conditions_named

    print(f"e4p demo's data: 30 pt, 10 pm episodes, chunks of 16; demo --seed 0..{seeds - 1}")
    rows = {k: [] for k in folds}
    for seed in range(seeds):
        ch = {s: make_chunks(demonstrations(get_task(DEFAULT_TASK[s]), s, n, conditions_named(c, s), seed + 1), 16)
              for s, n, c in (("pt", 30, "narrow"), ("pm", 10, "full"))}
        for k in folds:
            r = diagnose_pm(ch["pt"], ch["pm"], seed=0, folds=k)
            rows[k].append((r.t_pm, *r.t_pm_ci, r.p_global))
            print(f"  --seed {seed}, folds {k}: {reading(r)}", flush=True)
    for k, v in rows.items():
        v = np.array(v)
        print(f"folds {k}: t_pm mean {v[:, 0].mean():.3f} sd {v[:, 0].std():.3f}; mean interval width "
              f"{np.mean(v[:, 2] - v[:, 1]):.3f}; above chance (p < 0.05 adjusted for the grid) in "
              f"{np.mean(v[:, 3] < 0.05):.0%}")


def study_data(cases: list[str]):
    """The paper study's pt (30 episodes of the narrow conditions, data seed 1) and, for each of `cases`
    ("control": s = 2 on pt's own conditions, or an imprecision s), its name, s and pm (10 episodes,
    data seed 2), as bench/paper_tables.py's projects hold them."""
    from paper_tables import H as CHUNK, knobs
    from e4p.data import make_chunks
    from e4p.sim import FULL, NARROW, get_task
    from e4p.sim.experts import demonstrations

    task = get_task("insert")
    pt = make_chunks(demonstrations(task, "pt", 30, NARROW, 1), CHUNK)
    rows = [("control (s = 2, pt's conditions)", 2.0, NARROW)] * ("control" in cases) + [
        (f"s = {float(s):g}", float(s), FULL) for s in cases if s != "control"]
    return pt, [(name, scale, make_chunks(demonstrations(task, "pm", 10, cond, 2, knobs("insert", scale)), CHUNK))
                for name, scale, cond in rows]


def imprecision(seeds: int, repeats: int, cases: list[str]) -> None:
    """t_pm of the paper study's pm at each imprecision s, and of its control (s = 2 on pt's own
    conditions), over diagnose_pm's seeds: the same data as bench/paper_tables.py's projects (pt 30
    episodes of the narrow conditions with data seed 1, pm 10 with data seed 2), whose run used seed 0
    and one repeat. `cases`: "control" and the imprecisions s to read."""
    pt, rows = study_data(cases)
    print(f"the paper study's pt (30 episodes) against its pm (10), chunks of {pt.horizon}, 5 folds, "
          f"{repeats} repeat{'s' if repeats > 1 else ''}; diagnose_pm seeds 0..{seeds - 1}")
    for name, _, pm in rows:
        v = []
        for seed in range(seeds):
            r = diagnose_pm(pt, pm, seed=seed, repeats=repeats)
            v.append((r.t_pm, r.p_global))
            print(f"  {name}, seed {seed}: {reading(r)}", flush=True)
        v = np.array(v)
        print(f"{name}: t_pm mean {v[:, 0].mean():.3f} sd {v[:, 0].std():.3f} (min {v[:, 0].min():.3f}, "
              f"max {v[:, 0].max():.3f}); above chance (p < 0.05 adjusted for the grid) in "
              f"{np.mean(v[:, 1] < 0.05):.0%} of seeds", flush=True)


def episode_places(pt: Chunks, pm: Chunks) -> dict[int, str]:
    """Where each pm episode lies against pt's: the mean of its chunks' first actions, in standard
    deviations of pt's episodes' means, per action dimension."""
    def means(c: Chunks) -> dict[int, np.ndarray]:
        a = c.first_actions()
        return {int(e): a[c.episode == e].mean(0) for e in np.unique(c.episode)}

    ref = np.stack(list(means(pt).values()))
    return {e: "(" + ", ".join(f"{z:+.1f}" for z in (m - ref.mean(0)) / ref.std(0)) + ")"
            for e, m in means(pm).items()}


def disagreement(seeds: int, cases: list[str]) -> None:
    """Each classifier's own held-out AUC(t) (`auc_folds`) on the paper study's pm, the pm episodes it
    held out and where they lie, and whether diagnose_pm warns that its classifiers disagree; then how
    often it warns so on `few_episodes_data` (pm N(0, σ²) against pt N(0, 1), every episode of a source
    drawn from one law), where no fold's held-out episodes differ from the others'."""
    pt, rows = study_data(cases)
    at = [0, 3, 7, 12]  # flow times 0, 0.13, 0.30 and 0.52 of the default grid of 24
    print(f"the paper study's pt (30 episodes) against its pm (10), 5 folds, one repeat; diagnose_pm seeds "
          f"0..{seeds - 1}. Per classifier: beat chance or not, the pm episodes it held out (where they lie: "
          "their first actions' mean in sd of pt's episodes' means, per dimension), its held-out AUC at t = "
          + ", ".join(f"{t:.2f}" for t in np.linspace(0, 1, 24)[at]))
    for name, _, pm in rows:
        places, fired = episode_places(pt, pm), 0
        for seed in range(seeds):
            r = diagnose_pm(pt, pm, seed=seed)
            fired += disagree(r)
            print(f"  {name}, seed {seed}: {reading(r)}", flush=True)
            for learned, eps, curve in zip(r.learned[0], r.held_out_pm[0], r.auc_folds[0]):
                print(f"    {'learned' if learned else 'left out':>8}  pm " + " ".join(f"{e} {places[e]}" for e in eps)
                      + "  AUC " + " ".join(f"{a:.2f}" for a in curve[at]), flush=True)
        print(f"{name}: the classifiers disagree at {fired} of {seeds} seeds", flush=True)
    print(f"pt 30 episodes, pm 10, 20 chunks each, H=4, d=2 (--left-out's data); 5 folds, one repeat; {seeds} seeds")
    for sd in (1.0, 1.2, 1.5):
        fired = [disagree(diagnose_pm(*few_episodes_data(sd, seed), seed=seed)) for seed in range(seeds)]
        print(f"  σ {sd:g}: the classifiers disagree at {sum(fired)} of {seeds} seeds", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--train-steps", type=int, default=10000)
    ap.add_argument("--fit-accuracy", action="store_true")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--folds", type=int, default=1, help="diagnose_pm's folds (1: one held-out split)")
    ap.add_argument("--few-episodes", action="store_true", help="t_pm from 30 pt and 10 pm episodes, by folds")
    ap.add_argument("--demo-data", action="store_true", help="t_pm from e4p demo's data, by folds")
    ap.add_argument("--imprecision", action="store_true",
                    help="t_pm of the paper study's pm at each imprecision, over diagnose_pm's seeds")
    ap.add_argument("--repeats", type=int, default=1, help="--imprecision: diagnose_pm's repeats")
    ap.add_argument("--cases", nargs="+", default=["control", "0.5", "1", "2", "4"],
                    help="--imprecision, --disagreement: 'control' and the imprecisions s to read")
    ap.add_argument("--left-out", action="store_true",
                    help="t_pm on exact cases from 10 pm episodes, with and without the classifiers that never "
                         "beat chance")
    ap.add_argument("--p-values", action="store_true",
                    help="how often the permutation test finds pm above chance, pm drawn from pt's law and not")
    ap.add_argument("--sigmas", type=float, nargs="+", default=[1.0, 1.2, 1.5],
                    help="--p-values: pm's standard deviations (pt's is 1)")
    ap.add_argument("--disagreement", action="store_true",
                    help="each classifier's held-out AUC(t) on the paper study's pm, and the disagreement warning")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    if args.disagreement:
        disagreement(2 if args.quick else args.seeds, args.cases)
    elif args.p_values:
        p_values(2 if args.quick else args.seeds, args.sigmas)
    elif args.left_out:
        left_out(2 if args.quick else args.seeds)
    elif args.imprecision:
        imprecision(2 if args.quick else args.seeds, args.repeats, args.cases)
    elif args.demo_data:
        demo_data(2 if args.quick else args.seeds, sorted({1, 5, args.folds}))
    elif args.few_episodes:
        few_episodes(2 if args.quick else args.seeds, sorted({1, 5, args.folds}))
    elif args.fit_accuracy:
        fit_accuracy(2 if args.quick else args.seeds, args.folds)
    else:
        cost([1000] if args.quick else args.sizes, args.train_steps, args.folds)


if __name__ == "__main__":
    main()
