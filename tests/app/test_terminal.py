"""How the CLI shows the service's fields in a terminal."""

from app.terminal import cell, table


def test_cells_read_as_a_person_reads_them():
    assert [cell(n, "size_bytes") for n in (512, 498_688, 5 << 30)] == ["512 B", "487.0 KiB", "5.0 GiB"]
    assert cell("2026-12-15T17:41:59.249310Z", "created_at") == "2026-12-15 17:41"
    assert cell(0.3, "progress") == "30%" and cell(1, "progress") == "100%"
    assert cell(0.91580744, "value") == "0.9158" and cell(None, "task_index") == ""
    assert cell({"pm": [0.8417183943580591, 1.0]}, "windows") == '{"pm": [0.8417, 1.0]}'
    tasks = [{"task_index": 0, "task": "insert the peg", "episodes": 2}, {"task_index": 3, "task": None, "episodes": 1}]
    assert cell(tasks, "tasks") == "0,3" and cell([], "tasks") == ""  # the names are `datasets show`'s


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
