"""Reading traces and truth files for `hil analyze`: candump -L text (ours and can-utils') and
whatever python-can's LogReader reads; bad lines and broken records are counted, never fatal."""

import csv
import gzip
import io
import math
import re
import warnings
from collections import Counter
from pathlib import Path

import can
import numpy as np

from dbc import limits

# Bad-frame kinds of the reader, before the receive checks (whose kinds are dbc.codec.REJECT_KINDS).
GARBLED = "garbled_line"          # a .log line that is not a candump -L frame
READER_ERROR = "reader_error"     # the python-can reader of a binary/other format raised; rest unread

# candump -L line: "(1700000000.123456) vcan0 123#0011223344556677" (hil record / python-can's
# canutils writer add " R" or " T"). Also accepted: 8-digit extended ids, remote "#R[dlc]",
# CAN FD "##<flags><data>"; the receive checks then reject what the DBC does not define.
CANDUMP_LINE = re.compile(
    r"^\(\s*\d+(?:\.\d*)?\)\s+\S+\s+(?:[0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})"
    r"#(?:(?:[0-9A-Fa-f]{2}){0,8}|R\d{0,2}|#[0-9A-Fa-f](?:[0-9A-Fa-f]{2}){0,64})(?:\s+[RTrt])?$")


class AnalyzeError(Exception):
    """A file cannot be read; one line for the user."""


def _open_text(path: Path):
    if path.suffix.lower() == ".gz":
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="utf-8", errors="replace")
    return open(path, encoding="utf-8", errors="replace")


def _is_candump_text(path: Path) -> bool:
    suffixes = [s.lower() for s in path.suffixes]
    if suffixes[-1:] == [".log"] or suffixes[-2:] == [".log", ".gz"]:
        return True
    known = {".asc", ".blf", ".csv", ".db", ".mf4", ".trc", ".gz"}
    if suffixes and suffixes[-1] in known:
        return False
    try:                                          # no known extension: sniff for candump lines
        with _open_text(path) as f:
            for _, line in zip(range(50), f):
                if CANDUMP_LINE.match(line.strip()):
                    return True
    except (OSError, UnicodeError, EOFError):
        return False
    return False


CHUNK_LINES = 20_000        # candump lines handed to python-can's reader at a time: memory stays flat over any length


def read_trace(path) -> tuple[list, Counter]:
    """All frames of a trace (in file order) and the bad-line counts of the reader."""
    bad = Counter()
    frames = list(iter_trace(path, bad))
    return frames, bad


def iter_trace(path, bad: Counter):
    """The frames of a trace one by one (in file order), counting bad lines in `bad`: an hour's
    trace (3 million frames) is never held in memory. Raises AnalyzeError at once, before the
    first frame, for a missing or unreadable file."""
    path = Path(path)
    if not path.is_file():
        raise AnalyzeError(f"trace not found: {path}")
    if _is_candump_text(path):
        try:
            f = _open_text(path)
        except OSError as exc:
            raise AnalyzeError(f"cannot read trace {path}: {exc}") from None
        return _candump_frames(f, path, bad)
    try:
        reader = can.LogReader(str(path))
    except ValueError as exc:
        raise AnalyzeError(f"cannot read trace {path}: {exc}") from None
    except OSError as exc:
        raise AnalyzeError(f"cannot read trace {path}: {exc.strerror or exc}") from None
    except Exception as exc:  # the binary readers raise their own parse errors on a broken header
        raise AnalyzeError(f"cannot read trace {path}: {type(exc).__name__}: {exc}") from None
    return _reader_frames(reader, bad)


def _candump_frames(f, path: Path, bad: Counter):
    """Pre-filter the lines ourselves: python-can's CanutilsLogReader aborts (raises) on the first
    malformed line, and a candump trace cut by Ctrl-C or with noise must still be analysed. Good
    lines go through the library reader CHUNK_LINES at a time; bad ones are counted."""
    good = []
    with f:
        try:
            for line in f:
                text = line.strip()
                if not text:
                    continue
                if CANDUMP_LINE.match(text):
                    good.append(text)
                    if len(good) >= CHUNK_LINES:
                        yield from _safe_iter(can.CanutilsLogReader(io.StringIO("\n".join(good) + "\n")), bad)
                        good = []
                else:
                    bad[GARBLED] += 1
        except (OSError, EOFError, gzip.BadGzipFile) as exc:
            raise AnalyzeError(f"cannot read trace {path}: {exc}") from None
    if good:
        yield from _safe_iter(can.CanutilsLogReader(io.StringIO("\n".join(good) + "\n")), bad)


def _reader_frames(reader, bad: Counter):
    yield from _safe_iter(reader, bad)
    try:
        reader.stop()
    except Exception:
        pass


def _safe_iter(reader, bad: Counter):
    """Iterate a python-can reader; a reader exception ends the read and is counted."""
    it = iter(reader)
    while True:
        try:
            msg = next(it)
        except StopIteration:
            return
        except Exception:
            bad[READER_ERROR] += 1
            return
        yield msg


def _load_numeric_csv(path: Path) -> dict | None:
    """The common case, a clean all-numeric CSV (the plant's), parsed by numpy's C reader: a campaign
    analyses every run and the cell-by-cell parse below was most of that. None when the file is not
    that (a bad cell, a ragged row): then the tolerant parse decides."""
    try:
        with open(path, encoding="utf-8") as f:
            header = next(line for line in f if not line.lstrip().startswith("#"))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")          # a header-only file: "input contained no data"
                table = np.loadtxt(f, delimiter=",", comments="#", ndmin=2, dtype=float)
    except (StopIteration, ValueError, UnicodeDecodeError, OSError):
        return None
    names = [h.strip().lower() for h in header.rstrip("\r\n").split(",")]
    if table.size and table.shape[1] != len(names):
        return None
    return {name: (table[:, j].copy() if table.size else np.asarray([], dtype=float)) for j, name in enumerate(names)}


def load_truth(path) -> dict:
    """Plant ground-truth CSV -> {lower-case column name: float array}.

    The columns are the plant's (plant.vehicle.TRUTH_COLUMNS); the analysis uses, where present,
    the per-wheel forces fx_w_n, fy_w_n, fz_w_n (w in fl/fr/rl/rr) and ax_mps2/ay_mps2.
    Non-numeric cells become NaN.
    """
    path = Path(path)
    if not path.is_file():
        raise AnalyzeError(f"truth CSV not found: {path}")
    fast = _load_numeric_csv(path)
    if fast is not None:
        return fast
    try:
        with open(path, newline="", encoding="utf-8", errors="replace") as f:
            rows = list(csv.reader(row for row in f if not row.lstrip().startswith("#")))
    except OSError as exc:
        raise AnalyzeError(f"cannot read truth CSV {path}: {exc.strerror or exc}") from None
    if not rows:
        raise AnalyzeError(f"truth CSV {path} is empty")
    header = [h.strip().lower() for h in rows[0]]
    data = {}
    for j, name in enumerate(header):
        col = []
        for row in rows[1:]:
            try:
                col.append(float(row[j]))
            except (IndexError, ValueError):
                col.append(math.nan)
        data[name] = np.asarray(col, dtype=float)
    return data


def truth_wheels(truth: dict, mu_default: float) -> dict:
    """{wheel: (fx, fy, fz, mu)} for the wheels whose three forces the truth CSV has."""
    wheels = {}
    for w in limits.WHEELS:
        comps = []
        for c in "xyz":
            comps.append(truth.get(f"f{c}_{w}_n"))     # the plant's names (plant.vehicle.TRUTH_COLUMNS)
        if any(v is None for v in comps):
            continue
        wheels[w] = (*comps, np.full_like(comps[0], mu_default))
    return wheels
