"""Saved-output regression tests: the diagnostics on fixed seeds must reproduce
the figures saved in tests/e4p/saved/, so silent numerical drift (a changed
default, a reordered random draw, a library upgrade) is caught.

Regenerate on purpose with E4P_REGENERATE_SAVED=1 and say why in the commit.
"""

import json
import os
from pathlib import Path

import numpy as np
import torch

from e4p.policy import FlowPolicy, PolicyConfig
from e4p.reliance import diagnose_tm
from e4p.separability import diagnose_pm

from ..helpers import gaussian_chunks
from .ddp_train import task

SAVED = Path(__file__).parent / "saved"


def check(name: str, got: dict, rtol: float) -> None:
    path = SAVED / f"{name}.json"
    if os.environ.get("E4P_REGENERATE_SAVED"):
        path.write_text(json.dumps(got, indent=1))
    want = json.loads(path.read_text())
    assert set(want) == set(got)
    for k in want:
        np.testing.assert_allclose(got[k], want[k], rtol=rtol, atol=rtol, err_msg=k)


def test_classifier_curve_is_unchanged():
    torch.set_num_threads(1)  # thread count changes float summation order
    try:
        pt, pm = gaussian_chunks(40, 10, 2, 2, 1.0, seed=1), gaussian_chunks(40, 10, 2, 2, 1.6, seed=2)
        # one held-out split (saved before cross-fitting existed), and the default 5 folds
        one = diagnose_pm(pt, pm, seed=3, n_flow_times=8, n_bootstrap=30, steps=200, folds=1)
        folds = diagnose_pm(pt, pm, seed=3, n_flow_times=8, n_bootstrap=30, steps=200)
    finally:
        torch.set_num_threads(os.cpu_count() or 1)
    for name, res in (("separability", one), ("separability_5_folds", folds)):
        check(name, {"auc": res.auc.tolist(), "ci_low": res.ci_low.tolist(), "ci_high": res.ci_high.tolist(),
                     "p_value": res.p_value.tolist(), "p_global": [res.p_global], "t_pm": [res.t_pm]}, rtol=2e-3)


def test_probe_curves_are_unchanged():
    torch.manual_seed(0)
    p = FlowPolicy(PolicyConfig(horizon=4, action_dim=2, context_dim=3, hidden=32, depth=2)).eval()
    res = diagnose_tm(p.velocity, task(), n_chunks=64, n_partner_maps=2, n_flow_times=8, n_bootstrap=30, seed=4)
    check("reliance", {"d_act": res.d_act.tolist(), "d_ctx": res.d_ctx.tolist(), "t_tm": [res.t_tm],
                       "d_act_low": res.d_act_low.tolist()}, rtol=1e-4)
