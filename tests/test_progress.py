"""The progress counters of atlasgs-process-data: rows of a COLMAP database that pycolmap holds open."""

import sqlite3

import pycolmap
import pytest

from atlasgs_ns.process.progress import count_rows, run_with_progress


def test_count_rows_reads_a_database_pycolmap_holds_open_from_another_process(tmp_path, monkeypatch):
    path = tmp_path / "database.db"
    db = pycolmap.Database.open(path)

    def no_connection_here(*args, **kwargs):  # this process's sqlite3 would drop pycolmap's SQLite locks
        raise sqlite3.OperationalError("opened in the process pycolmap writes from")

    monkeypatch.setattr(sqlite3, "connect", no_connection_here)
    try:
        assert count_rows(path, "cameras") == 0
        for _ in range(2):
            db.write_camera(pycolmap.Camera(model="PINHOLE", width=64, height=48, params=[50, 50, 32, 24]))
        assert count_rows(path, "cameras") == 2
    finally:
        db.close()


def test_count_rows_is_zero_for_a_missing_database_or_table(tmp_path):
    assert count_rows(tmp_path / "none.db", "keypoints") == 0
    with sqlite3.connect(tmp_path / "other.db") as connection:
        connection.execute("CREATE TABLE things (x INTEGER)")
    assert count_rows(tmp_path / "other.db", "keypoints") == 0


def test_run_with_progress_returns_the_value_and_reraises_the_error():
    class Bar:
        def __init__(self, **kwargs):
            self.n = 0

        def __enter__(self):
            return self

        def __exit__(self, *args):
            return False

        def update(self, k):
            self.n += k

    assert run_with_progress(lambda: 7, lambda: 0, 3, "x", "y", Bar) == 7
    with pytest.raises(ZeroDivisionError):
        run_with_progress(lambda: 1 / 0, lambda: 0, 3, "x", "y", Bar)
