"""The paper's tables on the simulated benchmark, driven through the service's HTTP API.

Generates demonstrations with `e4p.sim`, uploads them as LeRobot v3.0 zips,
queues diagnose_pm → diagnose_tm → train → evaluate (closed-loop, simulator)
jobs, and prints every table with ≥ 3 training seeds per cell. The boundaries
come from the offline diagnostics only: no cell is tuned on success.

    .venv/bin/python bench/paper_tables.py            # the whole study (about an hour on 2 cores)
    .venv/bin/python bench/paper_tables.py --quick    # one seed, tables 1-6, about 13 minutes
    .venv/bin/python bench/paper_tables.py --url http://host:8000 --key KEY   # against a running service

Writes bench/results/paper_tables.{md,json} and PNGs (AUC curve, reliance
curves, sweeps, imprecision and pt-amount curves).

The regime, chosen before any ε4P cell was run (see REGIME and docs/benchmark.md):
pt is 30 teleop episodes from the station's narrow conditions (marker ±0.3);
pm is 10 handheld episodes from the full conditions (marker ±0.5) with a
calibration offset of 2 clearances, jitter of 1 and latency of 1; tm is 10
episodes of the plug task; pt+ is 10 more teleop episodes (3 : 1 : 1 : 1, the
paper's ATX composition). Evaluation is on the full conditions. Calibrated
with pt-only and pt + pt+ runs only: 30 pt episodes succeed ~44 %, 40 ~50 %,
and training converges in 3000 steps at lr 3e-3 (docs/benchmark.md has the record).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common import ADMIN, ROOT, Service
from e4p.client import Client, E4PError
from e4p.sim import FULL, NARROW, TASKS, PmKnobs, write_demonstrations
from e4p.stats import wilson_interval

RESULTS = ROOT / "bench" / "results"
SAME = "insert-samept"  # the ablation project: the main project's data, pt's samples per step held fixed
COARSE2 = "coarse-strategies"  # the coarse data again, when --extend adds its tables 3, 5a, 5b to a saved run
H = 16  # action chunk; the policy executes 8 of them before asking again


@dataclass
class Regime:
    n_pt: int = 30
    n_pm: int = 10
    n_tm: int = 10
    n_ptplus: int = 10
    seeds: tuple = (0, 1, 2)
    steps: int = 3000
    lr: float = 3e-3
    eval_episodes: int = 300
    sweep: tuple = (0.1, 0.3, 0.5, 0.7, 0.9)
    reweight: tuple = (0.0, 0.25, 0.5)  # 1.0 is native pt+pm
    imprecision: tuple = (0.5, 1.0, 4.0)  # × clearance; 2.0 is the main project
    pt_amounts: tuple = (15, 8)  # 30 is the main project
    pm_amounts: tuple = (30, 60)  # 10 is the main project: does the pm diagnostic see more with more pm?
    same_pt_batch: bool = True  # the mixes again with a batch that keeps pt's samples per step at pt-only's
    beyond: bool = True
    diag: dict = field(default_factory=lambda: {"pm": {}, "tm": {}})

    @classmethod
    def quick(cls) -> "Regime":
        return cls(seeds=(0,), eval_episodes=200, sweep=(0.2, 0.5, 0.8), reweight=(0.0, 0.5), beyond=False)

    @classmethod
    def tiny(cls) -> "Regime":
        """For the test suite: every stage of the pipeline, seconds of compute."""
        return cls(n_pt=6, n_pm=3, n_tm=3, n_ptplus=3, seeds=(0,), steps=40, eval_episodes=20, sweep=(0.5,),
                   reweight=(), beyond=False,
                   diag={"pm": {"steps": 50, "n_bootstrap": 20, "n_flow_times": 6},
                         "tm": {"n_chunks": 32, "n_bootstrap": 20, "n_flow_times": 6, "n_partner_maps": 2}})


# the same absolute imprecision on every task: a handheld device's error does not scale with the slot
UNIT = TASKS["insert"].clearance


def knobs(task: str, scale: float = 2.0) -> PmKnobs:
    f = UNIT / TASKS[task].clearance
    return PmKnobs(offset=scale * f, jitter=scale / 2 * f, latency=1.0 * f)


class Study:
    def __init__(self, client: Client, regime: Regime, work: Path, log=print):
        self.c, self.r, self.work, self.log = client, regime, work, log
        self.datasets: dict[tuple[str, str], int] = {}  # (project, name) -> dataset id
        self.frames: dict[tuple[str, str], int] = {}  # (project, name) -> frames (= chunks: stride 1)
        self.pending: dict[int, tuple] = {}  # train job id -> cell key
        self.cells: dict[tuple, list[dict]] = {}  # cell key -> evaluation per seed
        self.boundaries: dict[str, dict] = {}
        self.skipped: dict[str, str] = {}  # cell -> why the service refused it
        self.t0 = time.time()

    # ---------------------------------------------------------------- data
    def project(self, name: str, task: str, data: dict) -> None:
        """Create a project and upload its datasets: name -> (source, task, episodes, conditions, seed, knobs)."""
        if not any(p["name"] == name for p in self.c.projects()):
            self.c.create_project(name, action_horizon=H, auto_diagnose=False)
        for ds_name, (source, ds_task, n, cond, seed, k) in data.items():
            path = write_demonstrations(self.work / name / f"{ds_name}.zip", source=source, episodes=n, task=ds_task,
                                        conditions=cond, seed=seed, pm=k, format="lerobot-zip")
            ds = self.c.upload(path, name, source, ds_name, resumable=False, progress=False)
            self.datasets[(name, ds_name)] = ds["id"]
            self.frames[(name, ds_name)] = ds["n_frames"]
        self.log(f"[{self.elapsed()}] {name}: uploaded {', '.join(data)}")

    def ids(self, project: str, *names: str) -> list[int]:
        return [self.datasets[(project, n)] for n in names]

    def elapsed(self) -> str:
        return f"{time.time() - self.t0:6.0f} s"

    # ---------------------------------------------------------------- jobs
    def wait_all(self, jobs: list[dict]) -> list[dict]:
        return [self.c.wait(j, progress=False, max_poll=2.0, check=True) for j in jobs]

    def diagnose_pm(self, project: str, pt: list[str], pm: list[str]) -> dict:
        return self.c.diagnose(project, "pm", pt_dataset_ids=self.ids(project, *pt),
                               pm_dataset_ids=self.ids(project, *pm), **self.r.diag["pm"])

    def train(self, key: tuple, project: str, data: dict, admission, seed: int, **extra) -> dict:
        params = {"datasets": {s: self.ids(project, *names) for s, names in data.items()}, "steps": self.r.steps,
                  "lr": self.r.lr, "batch_size": extra.pop("batch_size", 256), "seed": seed, "val_fraction": 0.0,
                  "checkpoint_every": self.r.steps, "log_every": max(10, self.r.steps // 20), **extra}
        try:
            j = self.c.train(project, admission, **params)
        except E4PError as e:  # e.g. t_pm = 1 admits the pm it names nowhere: say so, run the rest
            if e.status != 422:
                raise
            self.skipped[" / ".join(map(str, key))] = str(e.detail)
            self.log(f"[{self.elapsed()}] {' / '.join(map(str, key))}: not trainable: {e.detail}")
            return None
        self.pending[j["id"]] = (key, project, seed)
        return j

    def evaluate_all(self, task_of: dict) -> None:
        """Evaluate every finished training job as it finishes (success in closed loop)."""
        evals = {}
        train_jobs = list(self.pending)
        while train_jobs or evals:
            for jid in list(train_jobs):
                j = self.c.job(jid)
                if j["status"] in ("failed", "cancelled"):
                    raise RuntimeError(f"training job {jid} {j['status']}: {j.get('error')}")
                if j["status"] == "succeeded":
                    key, project, seed = self.pending[jid]
                    sim = {"task": task_of[project], "episodes": self.r.eval_episodes, "seed": 12345,
                           "conditions": "full"}
                    # ahead of queued training, so results arrive while the study runs
                    e = self.c.submit(project, "evaluate", {"run_id": j["result"]["run_id"], "simulator": sim},
                                      priority=1)
                    evals[e["id"]] = (key, seed, j["result"]["run_id"])
                    train_jobs.remove(jid)
            for eid in list(evals):
                e = self.c.job(eid)
                if e["status"] in ("failed", "cancelled"):
                    raise RuntimeError(f"evaluation job {eid} {e['status']}: {e.get('error')}")
                if e["status"] == "succeeded":
                    key, seed, run_id = evals.pop(eid)
                    self.cells.setdefault(key, []).append({**e["result"], "seed": seed, "run_id": run_id})
                    self.log(f"[{self.elapsed()}] {' / '.join(map(str, key))} seed {seed}: "
                             f"{e['result']['success_rate']:.3f}")
            time.sleep(1.0)
        self.pending.clear()

    # ---------------------------------------------------------------- figures
    def cell(self, key: tuple) -> dict:
        rows = self.cells.get(key, [])
        if not rows:
            return {"mean": float("nan"), "std": float("nan"), "n": 0}
        rates = np.array([r["success_rate"] for r in rows])
        k, n = sum(r["successes"] for r in rows), sum(r["episodes"] for r in rows)
        lo, hi = wilson_interval(k, n)
        return {"mean": float(rates.mean()), "std": float(rates.std(ddof=1)) if len(rates) > 1 else 0.0,
                "seeds": len(rates), "per_seed": rates.round(4).tolist(), "pooled_ci": [lo, hi], "episodes": n}


def fmt(c: dict) -> str:
    if not c.get("seeds"):
        return "— (not trainable)" if c.get("skipped") else "—"
    return f"{100 * c['mean']:.1f} ± {100 * c['std']:.1f} [{100 * c['pooled_ci'][0]:.0f}, {100 * c['pooled_ci'][1]:.0f}]"


def run_study(client: Client, r: Regime, work: Path, log=print, saved: dict | None = None) -> dict:
    """Run every cell of the regime; with `saved` (an earlier run's JSON), only the
    beyond-the-paper projects it lacks, merged into it."""
    st = Study(client, r, work, log)
    main, coarse = "insert", "coarse"
    full, narrow = FULL, NARROW

    def base(task: str, pm_scale: float = 2.0, n_pt: int | None = None, n_pm: int | None = None,
             pm_conditions=full) -> dict:
        return {"pt": ("pt", task, n_pt or r.n_pt, narrow, 1, None),
                "pm": ("pm", task, n_pm or r.n_pm, pm_conditions, 2, knobs(task, pm_scale)),
                "tm": ("tm", "plug", r.n_tm, full, 3, None),
                "pt+": ("pt", task, r.n_ptplus, narrow, 4, None)}

    def pt_pm(**kw) -> dict:
        return {k: v for k, v in base("insert", **kw).items() if k in ("pt", "pm")}

    extra = {}
    if r.beyond:
        extra["insert-control"] = pt_pm(pm_conditions=narrow)
        extra.update({f"insert-pm{s:g}": pt_pm(pm_scale=s) for s in r.imprecision})
        extra.update({f"insert-pt{n}": pt_pm(n_pt=n) for n in r.pt_amounts})
        extra.update({f"insert-pmn{n}": pt_pm(n_pm=n) for n in r.pm_amounts})
    if r.beyond and r.same_pt_batch:
        extra[SAME] = base("insert")  # the main project's data; windows taken from the main project's boundaries
    mains = (main, coarse)
    strategy_projects = [main, coarse]  # tables 3, 5a and 5b
    if saved is not None:
        mains = ()
        extra = {p: d for p, d in extra.items() if p not in saved["boundaries"] and p not in saved.get("same_pt", {})}
        strategy_projects = [p for p in strategy_projects if f"{p} / opposite / pt+pm" not in saved["cells"]
                             and f"{p} / opposite / pt+pm" not in saved.get("skipped", {})]
        if strategy_projects:  # an earlier run without them: their data again, in a project of its own
            extra[COARSE2] = base("coarse")
    task_of = {main: "insert", coarse: "coarse", **{p: "insert" for p in extra}, COARSE2: "coarse"}
    for p in mains:
        st.project(p, task_of[p], base(task_of[p]))
    for p, data in extra.items():
        st.project(p, task_of[p], data)

    # stage 1: t_pm everywhere, and the pt-only runs whose seed 0 the reliance probe reads
    diag = [st.diagnose_pm(p, ["pt"], ["pm"]) for p in (*mains, *extra) if p not in (SAME, COARSE2)]
    pt_only = {p: [st.train((p, "native", "pt"), p, {"pt": ["pt"]}, "native", s) for s in r.seeds] for p in mains}
    probe_runs = {}
    for p in mains:
        j = st.c.wait(pt_only[p][0], progress=False, max_poll=2.0, check=True)
        probe_runs[p] = j["result"]["run_id"]
        diag.append(st.c.diagnose(p, "tm", run_id=probe_runs[p], pt_dataset_ids=st.ids(p, "pt"), **r.diag["tm"]))
    st.wait_all(diag)
    for p in (*mains, *extra):
        if p not in (SAME, COARSE2):
            st.boundaries[p] = client.boundaries(p)
    log(f"[{st.elapsed()}] boundaries: " + "; ".join(
        f"{p}: t_pm {v['t_pm']['value']:.3f}" + (f", t_tm {v['t_tm']['value']:.3f}" if v.get("t_tm") else "")
        for p, v in st.boundaries.items()))

    # stage 2: every other cell, all seeds
    mixes = {"pt+pm": {"pt": ["pt"], "pm": ["pm"]}, "pt+tm": {"pt": ["pt"], "tm": ["tm"]},
             "pt+pm+tm": {"pt": ["pt"], "pm": ["pm"], "tm": ["tm"]}}
    for s in r.seeds:
        for p in mains:
            for mix, data in mixes.items():
                st.train((p, "native", mix), p, data, "native", s)
                st.train((p, "e4p", mix), p, data, "e4p", s)
            st.train((p, "native", "pt+pt+"), p, {"pt": ["pt", "pt+"]}, "native", s)
        for label in strategy_projects:
            where = label if label in mains else COARSE2
            bl = st.boundaries.get(label) or saved["boundaries"][label]
            lt_pm, lt_tm = bl["t_pm"]["value"], bl["t_tm"]["value"]
            opposite = {"pt+pm": {"pt": [0, 1], "pm": [0, lt_pm]}, "pt+tm": {"pt": [0, 1], "tm": [lt_tm, 1]}}
            for mix in ("pt+pm", "pt+tm"):
                st.train((label, "opposite", mix), where, mixes[mix], "opposite" if where == label else opposite[mix], s)
            for w in r.reweight:
                st.train((label, "reweight", w), where, mixes["pt+pm"], "native", s, loss_weights={"pm": w})
            for t in r.sweep:
                st.train((label, "sweep_pm", t), where, mixes["pt+pm"], {"pt": [0, 1], "pm": [t, 1]}, s)
                st.train((label, "sweep_tm", t), where, mixes["pt+tm"], {"pt": [0, 1], "tm": [0, t]}, s)
        for p in extra:
            if p in (SAME, COARSE2):
                continue
            if p.startswith("insert-pt"):
                st.train((p, "native", "pt"), p, {"pt": ["pt"]}, "native", s)
            st.train((p, "native", "pt+pm"), p, mixes["pt+pm"], "native", s)
            st.train((p, "e4p", "pt+pm"), p, mixes["pt+pm"], "e4p", s)
    same = {}
    if SAME in extra:
        # does an imperfect source cost pt success only through its share of the batch? Give pt the
        # 256 samples per step it has alone, and the other source its π-share on top
        bmain = st.boundaries.get(main) or saved["boundaries"][main]
        t_pm, t_tm = bmain["t_pm"]["value"], bmain["t_tm"]["value"]
        windows = {"pt+pm": {"pt": [0, 1], "pm": [t_pm, 1]}, "pt+tm": {"pt": [0, 1], "tm": [0, t_tm]}}
        for mix in ("pt+pm", "pt+tm"):
            other = mix.split("+")[1]
            n_pt, n_o = st.frames[(SAME, "pt")], st.frames[(SAME, other)]
            batch = round(256 * (n_pt + n_o) / n_pt)
            same[mix] = {"batch_size": batch, "pt_share": n_pt / (n_pt + n_o), "windows": windows[mix]}
            for s in r.seeds:
                st.train((SAME, "native", mix), SAME, mixes[mix], "native", s, batch_size=batch)
                st.train((SAME, "e4p", mix), SAME, mixes[mix], windows[mix], s, batch_size=batch)
    log(f"[{st.elapsed()}] queued {len(st.pending)} training runs")
    st.evaluate_all(task_of)
    res = saved or {"regime": r.__dict__, "boundaries": {}, "probe_runs": {}, "cells": {}, "raw": {}, "skipped": {},
                    "elapsed_s": 0.0}
    res["regime"] = {**r.__dict__, "seeds": list(r.seeds)}
    res["boundaries"].update(st.boundaries)
    res["probe_runs"].update(probe_runs)
    res["cells"].update({" / ".join(map(str, k)): st.cell(k) for k in st.cells})
    res["raw"].update({" / ".join(map(str, k)): v for k, v in st.cells.items()})
    res["skipped"].update(st.skipped)
    res.setdefault("same_pt", {}).update({SAME: same} if same else {})
    res["elapsed_s"] += time.time() - st.t0
    if saved is None:
        b = st.boundaries[main]
        res.update(curves={"auc": client.curves(main, "auc"), "reliance": client.curves(main, "reliance")},
                   t_pm=b["t_pm"]["value"], t_tm=b["t_tm"]["value"])
    return res


# -------------------------------------------------------------------- reporting

def tables(res: dict) -> str:
    cells, r = res["cells"], res["regime"]

    def c(*k) -> dict:
        name = " / ".join(map(str, k))
        return cells.get(name, {"skipped": res["skipped"].get(name)})

    out = []
    b = res["boundaries"]
    out.append(f"Regime: pt {r['n_pt']} (narrow conditions), pm {r['n_pm']} (full; offset 2, jitter 1, latency 1 "
               f"× clearance), tm {r['n_tm']} (plug task), pt+ {r['n_ptplus']}; {len(r['seeds'])} training seed(s) "
               f"per cell, {r['steps']} steps; {r['eval_episodes']} closed-loop episodes per run on the full "
               "conditions. Cells: mean ± std over seeds in %, [95 % Wilson interval of the pooled episodes].\n")
    out.append("Boundaries (offline diagnostics only): " + "; ".join(
        f"{p} t_pm = {v['t_pm']['value']:.3f} [{v['t_pm']['ci_low']:.3f}, {v['t_pm']['ci_high']:.3f}]"
        + (f", t_tm = {v['t_tm']['value']:.3f} [{v['t_tm']['ci_low']:.3f}, {v['t_tm']['ci_high']:.3f}]"
           if v.get("t_tm") else "") for p, v in b.items()) + "\n")
    warned = [(p, k, w) for p, v in b.items() for k in ("t_pm", "t_tm") if v.get(k) for w in v[k].get("warnings", [])]
    if warned:
        out.append("Warnings the diagnostics returned with their boundaries:\n")
        out += [f"- {p} {k}: {w}" for p, k, w in warned]
        out.append("")
    for p, title in (("insert", "precise insertion (clearance 0.4 % of the workspace)"),
                     ("coarse", "coarse task (clearance 5 %)")):
        out.append(f"### Tables 1-2 — native co-training vs ε4P, {title}\n")
        out.append("| mix | native | ε4P |\n|---|---|---|")
        out.append(f"| pt | {fmt(c(p, 'native', 'pt'))} | (same) |")
        for mix in ("pt+pm", "pt+tm", "pt+pm+tm"):
            out.append(f"| {mix} | {fmt(c(p, 'native', mix))} | {fmt(c(p, 'e4p', mix))} |")
        out.append("")
    for p, task in (("insert", "precise task"), ("coarse", "coarse task")):
        out.append(f"### Table 3 — admission strategies ({task})\n")
        out.append("| source | ε4P window | opposite window | native [0, 1] |\n|---|---|---|---|")
        for mix in ("pt+pm", "pt+tm"):
            out.append(f"| {mix} | {fmt(c(p, 'e4p', mix))} | {fmt(c(p, 'opposite', mix))} | "
                       f"{fmt(c(p, 'native', mix))} |")
        out.append("")
    for p in ("insert", "coarse"):
        pt, ptp = c(p, "native", "pt"), c(p, "native", "pt+pt+")
        if not ptp.get("seeds"):
            continue
        out.append(f"### Table 4 — additional perfect data ({p})\n")
        out.append("| training data | success |\n|---|---|")
        out.append(f"| pt | {fmt(pt)} |\n| pt + pt+ | {fmt(ptp)} |")
        drops = []
        for mix in ("pt+pm", "pt+tm"):
            e = c(p, "e4p", mix)
            out.append(f"| {mix} (ε4P) | {fmt(e)} |")
            if e.get("seeds"):
                drops.append(ptp["mean"] - e["mean"])
        if drops:
            out.append(f"\nAverage drop from pt+ to ε4P with an imperfect source instead: "
                       f"{100 * np.mean(drops):.1f} points.\n")
    for p, task in (("insert", "precise task"), ("coarse", "coarse task")):
        if r["reweight"]:
            out.append(f"### Figure 5a — global loss reweighting of pm over [0, 1] ({task})\n")
            out.append("| w_pm | success |\n|---|---|")
            for w in r["reweight"]:
                out.append(f"| {w:g} | {fmt(c(p, 'reweight', w))} |")
            out.append(f"| 1 (native) | {fmt(c(p, 'native', 'pt+pm'))} |")
            out.append(f"| ε4P [t_pm, 1] | {fmt(c(p, 'e4p', 'pt+pm'))} |\n")
        bp = b[p]
        out.append(f"### Figure 5b — dense sweep of the boundaries ({task}; diagnosed t_pm = "
                   f"{bp['t_pm']['value']:.3f}, t_tm = {bp['t_tm']['value']:.3f})\n")
        out.append("| t | pm on [t, 1] | tm on [0, t] |\n|---|---|---|")
        for t in r["sweep"]:
            out.append(f"| {t:g} | {fmt(c(p, 'sweep_pm', t))} | {fmt(c(p, 'sweep_tm', t))} |")
        out.append("")
    if r["beyond"]:
        out.append("### Beyond the paper — pm imprecision s (offset s, jitter s/2, in clearances) and the amounts of data\n")
        out.append("| project | t_pm | pt only | native pt+pm | ε4P pt+pm |\n|---|---|---|---|---|")
        rows = [("insert-control", "pm on pt's own conditions (control)")]
        rows += [(f"insert-pm{s:g}", f"pm imprecision s = {s:g}") for s in sorted(r["imprecision"])]
        rows.insert(1 + sum(s < 2 for s in r["imprecision"]), ("insert", "pm imprecision s = 2 (main)"))
        rows += [(f"insert-pt{n}", f"{n} pt episodes") for n in r["pt_amounts"]]
        rows += [(f"insert-pmn{n}", f"{n} pm episodes") for n in r.get("pm_amounts", ())]
        for p, label in rows:
            if p not in b:
                continue
            pt = c(p, "native", "pt") if p.startswith("insert-pt") else c("insert", "native", "pt")
            out.append(f"| {label} | {b[p]['t_pm']['value']:.3f} | {fmt(pt)} | {fmt(c(p, 'native', 'pt+pm'))} | "
                       f"{fmt(c(p, 'e4p', 'pt+pm'))} |")
        out.append("")
    for mix, info in res.get("same_pt", {}).get(SAME, {}).items():
        if mix == "pt+pm":
            out.append("### Beyond the paper — pt's samples per step held at pt-only's\n")
            out.append("The mixes again with the batch grown so that pt keeps 256 samples per step (its π-share "
                       "stays what it was, the other source rides on top); ε4P uses the main project's boundaries.\n")
            out.append("| mix | batch | pt share | pt only (256) | native | ε4P |\n|---|---|---|---|---|---|")
        out.append(f"| {mix} | {info['batch_size']} | {info['pt_share']:.2f} | {fmt(c('insert', 'native', 'pt'))} | "
                   f"{fmt(c(SAME, 'native', mix))} | {fmt(c(SAME, 'e4p', mix))} |")
    out.append("")
    return "\n".join(out)


def verdict(res: dict) -> str:
    """What the numbers say, computed, so the summary cannot drift from them."""
    cells = res["cells"]

    def m(*k):
        return cells.get(" / ".join(map(str, k)), {}).get("mean", float("nan"))

    lines = []
    for p in ("insert", "coarse"):
        pt = m(p, "native", "pt")
        for mix in ("pt+pm", "pt+tm", "pt+pm+tm"):
            n, e = m(p, "native", mix), m(p, "e4p", mix)
            lines.append(f"- {p} {mix}: native {100 * n:.1f}, ε4P {100 * e:.1f} (pt only {100 * pt:.1f}): ε4P is "
                         f"{_than(e, n)} native and {_than(e, pt)} pt only.")
    return "\n".join(lines)


def _than(a: float, b: float) -> str:
    if np.isnan(a) or np.isnan(b):
        return "not comparable with (a cell did not run)"
    return "above" if a > b else "level with" if a == b else "below"


def plots(res: dict, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    auc = res["curves"]["auc"]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.fill_between(auc["t"], auc["ci_low"], auc["ci_high"], alpha=0.25, label="95 % band")
    ax.plot(auc["t"], auc["auc"], "o-", ms=3, label="held-out AUC")
    ax.plot(auc["t"], auc["auc_fit"], "-", label="monotone fit")
    ax.axhspan(0.5 - auc["sigma"], 0.5 + auc["sigma"], color="grey", alpha=0.15, label="0.5 ± σ")
    ax.axvline(res["t_pm"], color="k", ls="--", label=f"t_pm = {res['t_pm']:.2f}")
    ax.set(xlabel="flow time t (1 = noise)", ylabel="AUC pm vs pt", title="Separability of pm (precise task)")
    ax.legend(fontsize=7)
    paths.append(_save(fig, out / "auc_curve.png"))
    rel = res["curves"]["reliance"]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for k, lab in (("d_act", "reliance on the noised action"), ("d_ctx", "reliance on the context")):
        ax.fill_between(rel["t"], rel[f"{k}_low"], rel[f"{k}_high"], alpha=0.25)
        ax.plot(rel["t"], rel[k], "o-", ms=3, label=lab)
    ax.axvline(res["t_tm"], color="k", ls="--", label=f"t_tm = {res['t_tm']:.2f}")
    ax.set(xlabel="flow time t (1 = noise)", ylabel="velocity change", title="Reliance of the pt-only policy")
    ax.legend(fontsize=7)
    paths.append(_save(fig, out / "reliance_curves.png"))
    cells, r = res["cells"], res["regime"]

    def series(prefix: str, xs):
        ms = [cells.get(f"{prefix} / {x}", {}) for x in xs]
        return (np.array([q.get("mean", np.nan) for q in ms]), np.array([q.get("std", np.nan) for q in ms]))

    for p, name in (("insert", ""), ("coarse", "_coarse")):
        pt_p = cells.get(f"{p} / native / pt", {})
        if r["reweight"]:
            ws = list(r["reweight"])
            mean, std = series(f"{p} / reweight", ws)
            nat = cells.get(f"{p} / native / pt+pm", {})
            ws, mean = ws + [1.0], np.append(mean, nat.get("mean", np.nan))
            std = np.append(std, nat.get("std", np.nan))
            fig, ax = plt.subplots(figsize=(5, 3.5))
            ax.errorbar(ws, mean, std, marker="o", capsize=3, label="w_pm on [0, 1]")
            _hline(ax, cells.get(f"{p} / e4p / pt+pm"), "ε4P", color="C1", ls="--")
            _hline(ax, pt_p, "pt only", color="grey", ls=":")
            ax.set(xlabel="w_pm", ylabel="success", title=f"Sweep (a): global reweighting ({p})")
            ax.legend(fontsize=7)
            paths.append(_save(fig, out / f"sweep_reweight{name}.png"))
        fig, ax = plt.subplots(figsize=(6, 3.5))
        bp = res["boundaries"][p]
        for kind, lab, t in (("sweep_pm", "pm on [t, 1]", bp["t_pm"]["value"]),
                             ("sweep_tm", "tm on [0, t]", bp["t_tm"]["value"])):
            mean, std = series(f"{p} / {kind}", r["sweep"])
            line = ax.errorbar(r["sweep"], mean, std, marker="o", capsize=3, label=lab)
            ax.axvline(t, color=line[0].get_color(), ls="--", lw=1)
        _hline(ax, pt_p, "pt only", color="grey", ls=":")
        ax.set(xlabel="boundary t (dashed: diagnosed)", ylabel="success", title=f"Sweep (b): boundaries ({p})")
        ax.legend(fontsize=7)
        paths.append(_save(fig, out / f"sweep_boundaries{name}.png"))
    pt = cells.get("insert / native / pt", {})
    if r["beyond"]:
        scales = sorted([*r["imprecision"], 2.0])
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
        for method, lab in (("native", "native pt+pm"), ("e4p", "ε4P pt+pm")):
            ms = [cells.get(f"{'insert' if s == 2.0 else f'insert-pm{s:g}'} / {method} / pt+pm", {}) for s in scales]
            axes[0].errorbar(scales, [q.get("mean", np.nan) for q in ms], [q.get("std", np.nan) for q in ms],
                             marker="o", capsize=3, label=lab)
        axes[0].axhline(pt.get("mean", np.nan), color="grey", ls=":", label="pt only")
        axes[0].set(xscale="log", xlabel="pm offset (× clearance)", ylabel="success", title="pm imprecision")
        amounts = sorted([*r["pt_amounts"], r["n_pt"]])
        for method, mix, lab in (("native", "pt", "pt only"), ("native", "pt+pm", "native pt+pm"),
                                 ("e4p", "pt+pm", "ε4P pt+pm")):
            ms = [cells.get(f"{'insert' if n == r['n_pt'] else f'insert-pt{n}'} / {method} / {mix}", {})
                  for n in amounts]
            axes[1].errorbar(amounts, [q.get("mean", np.nan) for q in ms], [q.get("std", np.nan) for q in ms],
                             marker="o", capsize=3, label=lab)
        axes[1].set(xlabel="pt episodes", ylabel="success", title="amount of pt")
        for a in axes:
            a.legend(fontsize=7)
        paths.append(_save(fig, out / "beyond.png"))
    return paths


def _hline(ax, cell: dict | None, label: str, **style) -> None:
    if cell and cell.get("seeds"):
        ax.axhline(cell["mean"], label=label, **style)


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="one seed, tables 1-6 with a coarse sweep")
    mode.add_argument("--tiny", action="store_true", help="the test suite's smoke run: seconds of training")
    ap.add_argument("--url", help="a running service (default: start one on a temporary data folder)")
    ap.add_argument("--key", default=os.environ.get("E4P_API_KEY"), help="its admin key")
    ap.add_argument("--workers", type=int, default=2, help="job processes of the service this script starts")
    ap.add_argument("--out", type=Path, default=RESULTS, help="where the tables, JSON and plots go")
    ap.add_argument("--from-json", type=Path, help="re-render the tables and plots of a saved run; train nothing")
    ap.add_argument("--extend", type=Path, help="a saved full run: add the beyond-the-paper projects it lacks")
    args = ap.parse_args(argv)
    if args.from_json:
        res = json.loads(args.from_json.read_text())
        text = tables(res) + "\n### What the numbers say\n\n" + verdict(res) + "\n"
        print(text)
        args.from_json.with_suffix(".md").write_text(text)
        plots(res, args.from_json.parent / args.from_json.stem.replace("paper_tables", "plots"))
        return res
    regime = Regime.tiny() if args.tiny else Regime.quick() if args.quick else Regime()
    work = Path(tempfile.mkdtemp(prefix="e4p-paper-"))
    svc = None
    try:
        if args.url:
            url, key = args.url, args.key
        else:
            # one BLAS thread per job process: two small trainings side by side beat one with two threads
            svc = Service(work / "var", OMP_NUM_THREADS=1, E4P_POLL_SECONDS=0.2).start_server(workers=args.workers)
            url, key = svc.url, ADMIN
        with Client(url, key) as client:
            saved = json.loads(args.extend.read_text()) if args.extend else None
            res = run_study(client, regime, work, log=lambda s: print(s, flush=True), saved=saved)
        text = tables(res) + "\n### What the numbers say\n\n" + verdict(res) + "\n"
        print("\n" + text)
        args.out.mkdir(parents=True, exist_ok=True)
        suffix = "_tiny" if args.tiny else "_quick" if args.quick else ""
        (args.out / f"paper_tables{suffix}.md").write_text(text)
        (args.out / f"paper_tables{suffix}.json").write_text(json.dumps(res, indent=1, default=str))
        res["plots"] = [str(p) for p in plots(res, args.out / (f"plots{suffix}" if suffix else "plots"))]
        print(f"wrote {args.out}/paper_tables{suffix}.md, .json and {len(res['plots'])} plots "
              f"in {res['elapsed_s']:.0f} s")
        return res
    finally:
        if svc is not None:
            svc.close()


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
