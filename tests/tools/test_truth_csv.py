"""The truth CSV reader: numpy's fast parse of a clean file gives what the tolerant cell-by-cell
parse gives; a file it cannot take (a bad cell, a ragged row) still reads, the bad cells NaN."""

import math

import numpy as np

from tools.analysis import reading


def test_fast_and_tolerant_parse_agree_and_bad_cells_are_nan(tmp_path, monkeypatch):
    clean = tmp_path / "truth.csv"
    clean.write_text("# plant truth\nTime_s, x_m,y_m\n0.001,0.025,1.5e-11\n0.002,0.05,-3\n")
    fast = reading.load_truth(clean)
    assert reading._load_numeric_csv(clean) is not None
    monkeypatch.setattr(reading, "_load_numeric_csv", lambda path: None)
    tolerant = reading.load_truth(clean)
    monkeypatch.undo()
    assert list(fast) == list(tolerant) == ["time_s", "x_m", "y_m"]
    for name in fast:
        assert np.array_equal(fast[name], tolerant[name])
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,x_m\n0.001,oops\n0.002\n0.003,0.5\n")
    assert reading._load_numeric_csv(bad) is None
    data = reading.load_truth(bad)
    assert math.isnan(data["x_m"][0]) and math.isnan(data["x_m"][1]) and data["x_m"][2] == 0.5
