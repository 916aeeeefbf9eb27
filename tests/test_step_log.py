"""Step logs: truncation back to a checkpoint's step, and the column upgrade of an older log."""

from __future__ import annotations

from frontend.train.step_log import read_rows, truncate_rows, write_rows


def test_rows_after_the_step_are_dropped_and_old_columns_upgraded(tmp_path):
    path = tmp_path / "log.csv"
    assert truncate_rows(path, 3, ("step", "loss")) == 0 and not path.exists()  # nothing to truncate
    write_rows(path, [{"step": k, "loss": 0.5 * k} for k in range(1, 6)], ("step", "loss"))
    assert truncate_rows(path, 3, ("step", "loss")) == 2
    rows, header = read_rows(path)
    assert header == ("step", "loss") and [r["step"] for r in rows] == ["1", "2", "3"]
    # same rows, a newer column set: rewritten with the new columns, nothing dropped
    assert truncate_rows(path, 3, ("step", "loss", "seconds")) == 0
    rows, header = read_rows(path)
    assert header == ("step", "loss", "seconds") and rows[2] == {"step": "3", "loss": "1.5", "seconds": ""}


def test_append_row_writes_into_a_log_replaced_under_the_run(tmp_path):
    """The training log is opened per row: a file swapped in by a checkout or ``git stash`` while a run goes
    on gets the later rows (a held handle wrote them into the unlinked file)."""
    import os

    from frontend.train.step_log import append_row, read_rows

    path = tmp_path / "log.csv"
    append_row(path, {"step": 1, "loss": 0.5}, ("step", "loss"))
    append_row(path, {"step": 2, "loss": 0.4}, ("step", "loss"))
    swap = tmp_path / "swap.csv"
    swap.write_text("step,loss\n1,0.5\n")  # an older version of the file, put back under the run
    os.replace(swap, path)
    append_row(path, {"step": 3, "loss": 0.3, "extra": 9}, ("step", "loss"))
    rows, fields = read_rows(path)
    assert fields == ("step", "loss") and [r["step"] for r in rows] == ["1", "3"]
    empty = tmp_path / "empty.csv"
    empty.touch()
    append_row(empty, {"step": 1, "loss": 0.1}, ("step", "loss"))
    assert read_rows(empty)[0] == [{"step": "1", "loss": "0.1"}]

