"""The simulator against exact answers: the expert always succeeds, a biased
expert fails exactly when its bias exceeds the clearance, pm's recording
errors have the documented sizes, and generated data reads back as written."""

import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from e4p.data import Keys, read_frames, scan
from e4p.sim import (CONTEXT_NAMES, FULL, NARROW, TASKS, Envs, PmKnobs, demonstrations, evaluate, expert_targets,
                     get_task, write_demonstrations)
from e4p.sim.experts import rollout_expert
from e4p.stats import wilson_interval

from ..helpers import ROOT


def test_wilson_interval_matches_published_values():
    # 81/263 is Newcombe's (1998) worked example; the others are the closed form worked by hand
    np.testing.assert_allclose(wilson_interval(0, 10), (0.0, 0.2775), atol=1e-4)
    np.testing.assert_allclose(wilson_interval(1, 10), (0.0179, 0.4042), atol=1e-4)
    np.testing.assert_allclose(wilson_interval(5, 10), (0.2366, 0.7634), atol=1e-4)
    np.testing.assert_allclose(wilson_interval(81, 263), (0.2553, 0.3662), atol=1e-4)
    # the closed-form ends: none or all of n successes bound the rate by exactly 0 or 1
    for n in (1, 7, 50, 200, 263):
        assert wilson_interval(0, n)[0] == 0.0 and wilson_interval(n, n)[1] == 1.0
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


@pytest.mark.parametrize("name", sorted(TASKS))
@pytest.mark.parametrize("conditions", [FULL, NARROW], ids=["full", "narrow"])
def test_expert_always_succeeds_and_every_episode_holds_a_chunk(name, conditions):
    rng = np.random.default_rng(0)
    eps, ok = rollout_expert(get_task(name), *conditions.sample(500, rng), rng)
    assert ok.all()
    assert min(len(o) for o, _ in eps) >= 17  # a full H = 16 chunk in every episode, as uploads require


class _Obs:
    def __init__(self, ctx):
        self.pos, self.socket, self.n = ctx[:, :2].astype(float), None, len(ctx)


def expert_chunks(task, bias=0.0):
    """The expert as a chunk policy that replans every step, reading the socket from the camera."""
    from e4p.sim.tasks import camera

    grid = np.linspace(-1, 1, 20001)
    feats = camera(grid)

    def act(ctx):
        o = _Obs(ctx)
        cam = ctx[:, 2:2 + feats.shape[1]]
        marker = grid[np.argmin(((cam[:, None, :] - feats[None]) ** 2).sum(-1), 1)]  # decode the camera
        o.socket = task.socket_x(marker) + bias
        return np.repeat(expert_targets(task, o)[:, None], 4, 1)

    return act


def test_closed_loop_success_is_exact_for_the_expert_and_for_a_biased_one():
    task = get_task("insert")
    c = task.clearance
    ok = evaluate(expert_chunks(task), task, episodes=300, execute=1, seed=1)
    assert (ok.successes, ok.contact_rate) == (300, 0.0)
    # aimed half a clearance off: still inside the slot; 1.5 clearances off: every episode touches a wall
    assert evaluate(expert_chunks(task, 0.5 * c), task, episodes=200, execute=1).success_rate == 1.0
    miss = evaluate(expert_chunks(task, 1.5 * c), task, episodes=200, execute=1)
    assert (miss.successes, miss.contact_rate) == (0, 1.0)
    assert (miss.ci_low, miss.ci_high) == pytest.approx(wilson_interval(0, 200))
    # the coarse slot forgives what the precise one does not
    coarse = get_task("coarse")
    assert evaluate(expert_chunks(coarse, 1.5 * c), coarse, episodes=200, execute=1).success_rate == 1.0


def test_a_diagonal_move_through_the_wall_edge_is_a_contact():
    task = replace(get_task("insert"), actuation_noise=0.0)
    envs = Envs(task, np.zeros(2), np.array([[0.02, 0.01], [0.0, 0.01]]), np.zeros((2, 4)), np.random.default_rng(0))
    envs.step(np.array([[0.0, -0.01], [0.0, -0.01]]))  # the first crosses y = 0 at x = 0.0133 > clearance
    assert envs.contact.tolist() == [True, False]


def test_a_peg_that_leaves_the_wall_band_through_its_side_is_a_contact_not_an_insertion():
    """Inside the slot at y = -0.03, then a step to 2.5 clearances aside at y = -0.05: the move
    ends below the wall, but crosses its bottom face at x = 0.02, inside the wall. Only the crossing
    of the top face and the end point were checked, so this read as inserted. The same goes for a
    peg that climbs out of the slot aslant and for a move that never leaves the band."""
    task = replace(get_task("insert"), actuation_noise=0.0)
    c = task.clearance
    start = np.array([[0.0, -0.03], [0.0, -0.03], [0.0, -0.01], [0.0, -0.02], [0.0, -0.04]])
    envs = Envs(task, np.zeros(5), start, np.zeros((5, 4)), np.random.default_rng(0))
    envs.step(np.array([[2.5 * c, -0.05], [0.5 * c, -0.05], [3 * c, 0.01], [1.5 * c, -0.03], [0.0, -0.06]]))
    assert envs.contact.tolist() == [True, False, True, True, False]
    assert envs.success.tolist() == [False, True, False, False, True]


def test_pm_recording_errors_have_the_documented_sizes():
    task = get_task("insert")
    c = task.clearance
    pt = demonstrations(task, "pt", 400, FULL, seed=3)
    # with every knob at 0 the handheld device records exactly what teleop records
    same = demonstrations(task, "pm", 400, FULL, seed=3, pm=PmKnobs(0, 0, 0))
    np.testing.assert_array_equal(same.actions, pt.actions)
    pm = demonstrations(task, "pm", 400, FULL, seed=3, pm=PmKnobs(offset=2.0, jitter=0.0, latency=0.0))
    # a calibration offset moves the whole recorded episode: actions and peg position alike
    err = pm.actions - pt.actions
    np.testing.assert_allclose(err, pm.context[:, :2] - pt.context[:, :2], atol=1e-6)
    per_episode = np.array([err[pm.episode == e].mean(0) for e in range(400)])
    assert np.allclose(err, per_episode[pm.episode], atol=1e-6)
    assert per_episode.std() == pytest.approx(2.0 * c, rel=0.1)
    jit = demonstrations(task, "pm", 400, FULL, seed=3, pm=PmKnobs(offset=0.0, jitter=1.0, latency=0.0))
    assert (jit.actions - pt.actions).std() == pytest.approx(c, rel=0.05)
    # latency: one frame of lag is `max_step / clearance` clearances of travel
    lag = demonstrations(task, "pm", 50, FULL, seed=3, pm=PmKnobs(0.0, 0.0, latency=task.max_step / c))
    ref = demonstrations(task, "pt", 50, FULL, seed=3)
    for e in range(50):
        a, b = lag.actions[lag.episode == e], ref.actions[ref.episode == e]
        np.testing.assert_allclose(a[1:], b[:-1], atol=1e-6)


def test_tm_follows_the_plug_mapping_and_carries_its_task_index(tmp_path):
    path = write_demonstrations(tmp_path / "tm", source="tm", episodes=6, seed=0)
    frames = read_frames(path, Keys("action", ("observation.state",)))
    assert frames.context.shape[1] == len(CONTEXT_NAMES) + 1 and set(frames.context[:, -1]) == {1.0}
    # the final action of every episode sits on the socket, which is opposite the marker
    from e4p.sim.tasks import camera

    grid = np.linspace(-1, 1, 20001)
    for _, s, e in frames.episode_bounds():
        marker = grid[np.argmin(((camera(grid) - frames.context[s, 2:8]) ** 2).sum(-1))]
        assert abs(frames.actions[e - 1, 0] + marker) < TASKS["plug"].clearance


@pytest.mark.parametrize("fmt,name", [("lerobot", "pt"), ("lerobot-zip", "pt.zip"), ("parquet", "pt.parquet")])
def test_generated_datasets_read_back_as_lerobot_v3(tmp_path, fmt, name):
    path = write_demonstrations(tmp_path / name, source="pt", episodes=5, seed=1, format=fmt)
    desc, _ = scan(path, horizon=16)
    assert (desc.n_episodes, desc.action_dim, desc.context_dim) == (5, 2, len(CONTEXT_NAMES) + 1)
    if fmt != "parquet":
        assert desc.format.startswith("lerobot") and "v3.0" in desc.format


def test_sim_generate_on_the_command_line(tmp_path):
    def e4p(*args):
        return subprocess.run([sys.executable, "-m", "app.cli", "sim", *args], cwd=ROOT, capture_output=True,
                              text=True, timeout=120)

    r = e4p("generate", str(tmp_path / "pm.zip"), "--source", "pm", "--episodes", "4", "--offset", "4")
    assert r.returncode == 0 and "wrote 4 pm episodes" in r.stdout, r.stderr
    assert scan(tmp_path / "pm.zip", horizon=16)[0].n_episodes == 4
    bad = e4p("generate", str(tmp_path / "x"), "--source", "pq", "--episodes", "4")
    assert bad.returncode == 2 and "source must be pt, pm or tm" in bad.stderr
    bad = e4p("generate", str(tmp_path / "x"), "--source", "pt", "--episodes", "4", "--task", "peg")
    assert bad.returncode == 2 and "unknown simulator task 'peg'" in bad.stderr
    assert not (tmp_path / "x").exists()
    # a folder that holds a dataset already is not written into: two runs' files mixed in it
    assert e4p("generate", str(tmp_path / "pt"), "--source", "pt", "--episodes", "3").returncode == 0
    again = e4p("generate", str(tmp_path / "pt"), "--source", "pm", "--episodes", "3")
    assert again.returncode == 2 and "holds files already: give a new (or empty) folder" in again.stderr
    assert scan(tmp_path / "pt", horizon=16)[0].n_episodes == 3
    (tmp_path / "a-file").write_text("")  # a folder inside a file cannot be made, even by root
    cannot = e4p("generate", str(tmp_path / "a-file" / "pt"), "--source", "pt", "--episodes", "3")
    assert cannot.returncode == 1 and "cannot write" in cannot.stderr and "Traceback" not in cannot.stderr
