"""How the CLI shows the service's fields in a terminal."""

from app.terminal import cell, table


def test_cells_read_as_a_person_reads_them():
    assert [cell(n, "size_bytes") for n in (512, 498_688, 5 << 30)] == ["512 B", "487.0 KiB", "5.0 GiB"]
    assert cell("2026-12-15T17:41:59.249310Z", "created_at") == "2026-12-15 17:41"
    assert cell(0.3, "progress") == "30%" and cell(1, "progress") == "100%"
    assert cell(0.91580744, "value") == "0.9158" and cell(None, "task_index") == ""
    assert cell({"pt": [0.0, 1.0], "pm": [0.8417183943580591, 1.0]}, "windows") == "pt=[0,1] pm=[0.8417,1]"
    assert cell({"pt": 0.5604619565217391, "pm": 0.4395380434782609}, "pi") == "pt=0.5605 pm=0.4395"
    assert cell({"tm": [1.886e-05, 0.27321]}, "t_ranges") == "tm=[1.886e-05,0.2732]"
    assert cell({"pt": 1.0, "pm": 0.25}, "loss_weights") == "pt=1 pm=0.25"
    assert cell({"pt": 1.0, "pm": 0.25}, "params") == '{"pt": 1.0, "pm": 0.25}'
    # the datasets a run or diagnosis read, the boundaries it used, as `e4p job` lists its params and result
    assert cell({"pt": [1, 4], "pm": [2]}, "dataset_ids") == cell({"pt": [1, 4], "pm": [2]}, "datasets") == \
        "pt=[1,4] pm=[2]"
    assert cell({"t_pm": 2, "t_tm": 1}, "boundary_ids") == "t_pm=2 t_tm=1"
    assert cell({"pm": "t_pm = 1: admits pm nowhere"}, "datasets") == '{"pm": "t_pm = 1: admits pm nowhere"}'
    tasks = [{"task_index": 0, "task": "insert the peg", "episodes": 2}, {"task_index": 3, "task": None, "episodes": 1}]
    assert cell(tasks, "tasks") == "0,3" and cell([], "tasks") == ""  # the names are `datasets show`'s
    # a worker's kinds and a project's context keys as their options take them, not JSON; none as JSON's []
    assert cell(["describe", "train"], "kinds") == "describe, train"
    assert cell(["observation.state"], "context_keys") == "observation.state" and cell([], "context_keys") == "[]"


def _datasets(capsys, monkeypatch, width: int) -> str:
    monkeypatch.setenv("COLUMNS", str(width))
    rows = [{"id": i, "source": "pm", "name": f"umi-session-{i:02d}.zarr.zip", "n_episodes": 10, "n_frames": 313,
             "fps": 10.0, "size_bytes": 12_390, "tasks": [], "created_at": "2026-12-15T17:56:39.192664Z"}
            for i in range(3)]
    table(rows, list(rows[0]), "demo: datasets")
    return capsys.readouterr().out


def test_a_table_on_80_columns_shows_every_column_whole_and_leaves_out_empty_ones(capsys, monkeypatch):
    out = _datasets(capsys, monkeypatch, 80)
    lines = out.splitlines()
    assert max(len(line) for line in lines) <= 80 and "…" not in out, out
    assert any(line.split() == ["id", "source", "name", "episodes", "frames", "fps", "size", "created"]
               for line in lines), out  # no tasks column: no row has one
    # the numbers, the size and the date whole on each row (the name folds if it must: it is the one
    # column a narrow terminal can split without losing what it says)
    assert sum("10   12.1 KiB  2026-12-15" in line for line in lines) == 3, out
    assert out.count("17:56") == 3, out  # the hour on the line below, not cut off at the edge
    out = _datasets(capsys, monkeypatch, 120)
    assert all(f"umi-session-{i:02d}.zarr.zip" in out for i in range(3)) and "2026-12-15 17:56" in out, out


def test_a_row_wider_than_the_terminal_breaks_its_time_then_folds_its_name_and_loses_nothing(capsys, monkeypatch):
    """rich narrows the widest column first: with a minimum width on the name it then set the row
    past the terminal's edge, and cut the time (and a tasks column) off there."""
    monkeypatch.setenv("COLUMNS", "80")
    rows = [{"id": 1, "source": "pm", "name": "umi-session-00.zarr.zip", "n_episodes": 10, "n_frames": 313,
             "fps": 10.0, "size_bytes": 12_390, "tasks": [{"task_index": 0}, {"task_index": 12}],
             "created_at": "2026-12-15T17:56:39.192664Z"}]
    table(rows, list(rows[0]), "demo: datasets")
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert max(len(line) for line in lines) <= 80, out
    assert "0,12" in out and "2026-12-15" in out and "17:56" in out, out
    assert "task" in lines[1].split() and "tasks" not in out, out  # task numbers, not a count
    assert "".join(line[12:30] for line in lines[3:]).replace(" ", "") == "umi-session-00.zarr.zip", out


def test_runs_compared_on_80_columns_fold_their_windows_by_source_and_keep_each_success_whole(capsys, monkeypatch):
    # rich narrowed the widest columns alike: "1/200 [0.001," above "0.028]", beside windows wider than
    # any one source's, and JSON windows broke "[0.0," from "1.0]"
    from app.terminal import success

    monkeypatch.setenv("COLUMNS", "80")
    ev = {"successes": 1, "episodes": 200, "ci_low": 0.0008831687156009814, "ci_high": 0.02777370439789293}
    rows = [{"run_id": i, "admission": a, "windows": {"pt": [0.0, 1.0], "pm": [pm, 1.0], "tm": [0.0, tm]},
             "pi": {"pt": 0.5604619565217391, "pm": 0.21263586956521738, "tm": 0.2269021739130435},
             "success": success(ev)} for i, a, pm, tm in ((2, "native", 0.0, 1.0), (3, "e4p", 0.8576729382100265,
                                                                                  0.27325378448040916))]
    table(rows, ["run_id", "admission", "windows", "pi", "final_val_loss", "success"], "demo: runs compared")
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert max(len(line) for line in lines) <= 80, out
    assert sum("1/200 [0.001, 0.028]" in line for line in lines) == 2, out
    words = [w for line in lines for w in line.split()]
    assert {"pm=[0.8577,1]", "tm=[0,0.2733]", "pt=0.5605"} <= set(words), out  # each source's whole
    assert success(None) is None


def test_runs_listed_with_their_figures_on_80_columns_keep_each_windows_source_whole(capsys, monkeypatch):
    # e4p runs list PROJECT, with a probe, a validation loss, an action MSE and a success: rich narrowed the
    # windows to "pm=[0.8533," above "1]" to make room for the figures
    from app.terminal import success

    monkeypatch.setenv("COLUMNS", "80")
    ev = {"successes": 0, "episodes": 200, "ci_low": 0.0, "ci_high": 0.018845}
    w = {"pt": [0.0, 1.0], "pm": [0.8532855269723024, 1.0], "tm": [0.0, 0.13050646538839533]}
    rows = [{"id": 2, "status": "succeeded", "admission": "e4p", "windows": w, "step": 3000, "final_val_loss": 1.0047,
             "action_mse": None, "success": success(ev)},
            {"id": 3, "status": "succeeded", "admission": "native", "windows": {s: [0.0, 1.0] for s in w}, "step": 300,
             "final_val_loss": 1.0695, "action_mse": 0.034989, "success": None},
            {"id": 1, "status": "succeeded", "admission": "native (probe)", "windows": {"pt": [0.0, 1.0]},
             "step": 2000, "final_val_loss": 0.1997, "action_mse": None, "success": None}]
    table(rows, ["id", "status", "admission", "windows", "step", "final_val_loss", "action_mse", "success"], "cell")
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert max(len(line) for line in lines) <= 80, out
    words = [w for line in lines for w in line.split()]
    assert {"pm=[0.8533,1]", "tm=[0,0.1305]", "succeeded", "1.005", "0.03499", "(probe)"} <= set(words), out
    assert any(line.rstrip().endswith("0/200 [0.000,") for line in lines), out  # the interval folds at its comma


def test_a_table_of_no_rows_prints_what_it_was_given_to_say_instead(capsys):
    table([], ["id", "source"], "atx: datasets", empty="no datasets in atx yet: e4p upload atx FILE --source pt")
    assert capsys.readouterr().out == "no datasets in atx yet: e4p upload atx FILE --source pt\n"
    table([], ["id", "source"], "atx: datasets")  # nothing to say: the header, as before
    assert "id" in capsys.readouterr().out


def test_a_commands_help_reflows_its_paragraphs_to_the_terminal(monkeypatch):
    # the docstring's own line breaks were kept: "… and the first" ended a short line at 80 columns
    from typer.testing import CliRunner

    from app.cli import cli

    monkeypatch.setenv("COLUMNS", "80")
    out = CliRunner().invoke(cli, ["upload", "--help"]).output
    lines = [line.strip() for line in out.splitlines()]
    first = next(i for i, line in enumerate(lines) if line.startswith("e4p upload atx day1/"))
    paragraph = lines[first:lines.index("", first)]
    assert all(len(line) >= 60 for line in paragraph[:-1]), paragraph  # full lines but the last
    assert " ".join(paragraph).startswith("e4p upload atx day1/ day2/ --source pt. Each is checked to exist before "
                                          "any is sent, and the first refused stops the rest")
