"""The results table: Parquet (pyarrow), one row per run keyed by the hash of its full
specification; rewritten atomically as runs finish, so a stopped campaign resumes from it.

Columns: spec_hash, scenario, controller, calibration, seed, ok, error, attempts, wall_s,
`sc_*` (the scenario file's keys), `p_*` (plant-parameter overrides), every scalar KPI, and
`result_json` (the full run dict, from which results.json and the reports are rebuilt).
Read it with `pandas.read_parquet(PATH)`.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pandas as pd

TABLE_NAME = "results.parquet"
FLUSH_EVERY_S = 2.0              # at most one rewrite per this many seconds while runs finish


def row_of(spec: dict, result: dict) -> dict:
    """One flat table row from a run's spec and its result dict."""
    row = {k: v for k, v in result.items()
           if not isinstance(v, (dict, list)) and k not in ("traceback",)}
    row.update({f"sc_{k}": v for k, v in spec["scenario"].items() if k != "name"})
    row.update({f"p_{k}": v for k, v in (spec.get("params_overrides") or {}).items()})
    row["result_json"] = json.dumps(result, default=str)
    return row


class ResultsTable:
    def __init__(self, path):
        self.path = Path(path)
        self.rows: dict[str, dict] = {}
        self._last_flush = 0.0
        if self.path.exists():
            for row in pd.read_parquet(self.path).to_dict("records"):
                self.rows[row["spec_hash"]] = row

    def done(self, key: str) -> dict | None:
        """The full result of a finished, ok run with this spec hash (None: run it)."""
        row = self.rows.get(key)
        return json.loads(row["result_json"]) if row is not None and row.get("ok") is True else None

    def add(self, spec: dict, result: dict) -> None:
        self.rows[result["spec_hash"]] = row_of(spec, result)
        if time.monotonic() - self._last_flush > FLUSH_EVERY_S:
            self.flush()

    def flush(self) -> Path:
        frame = pd.DataFrame(list(self.rows.values()))
        for col in frame.columns:         # a column of mixed kinds (e.g. str and float) is stored as text
            kinds = {type(v) for v in frame[col] if v is not None and not (isinstance(v, float) and v != v)}
            if len(kinds) > 1 and not kinds <= {int, float, bool}:
                frame[col] = frame[col].map(lambda v: None if v is None else str(v))
        tmp = self.path.with_suffix(".parquet.tmp")
        frame.to_parquet(tmp, engine="pyarrow", index=False)
        os.replace(tmp, self.path)
        self._last_flush = time.monotonic()
        return self.path
