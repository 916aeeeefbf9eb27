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
