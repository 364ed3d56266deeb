"""Plain-text columns of result rows, for the terminal output of the case matrices
(`hil fault-campaign`, `hil attack`): one header line, one line per row, values left-aligned."""


def cell(value) -> str:
    """A value as the tables print it: '-' for missing, floats to 3 decimals."""
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.3f}"
    return str(value)


def columns(rows: list[dict], cols: list[str]) -> list[str]:
    widths = {c: max(len(c), *(len(cell(r[c])) for r in rows)) for c in cols}
    lines = ["  ".join(c.ljust(widths[c]) for c in cols)]
    lines += ["  ".join(cell(r[c]).ljust(widths[c]) for c in cols) for r in rows]
    return lines
