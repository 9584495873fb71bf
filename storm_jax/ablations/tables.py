"""Result tables of the ablation notebooks: markdown text, and CSV files when asked for.

    print(markdown_table(rows))            # rows: list of dicts with the same keys
    save_table(rows, "planar_sampling")    # writes $STORM_JAX_NOTEBOOK_OUTPUT/planar_sampling.csv if set
"""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path
from typing import Sequence

OUTPUT_ENV = "STORM_JAX_NOTEBOOK_OUTPUT"


def _cell(value, digits: int) -> str:
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if math.isnan(value):
            return "-"
        if math.isinf(value):
            return "inf"
        if abs(value) >= 1e4 or 0 < abs(value) < 1e-3:
            return f"{value:.{digits}g}"
        return f"{value:.{digits}f}"
    return str(value)


def markdown_table(rows: Sequence[dict], columns: Sequence[str] | None = None, digits: int = 3) -> str:
    """A GitHub-markdown table of `rows` (dicts); columns default to the first row's keys."""
    rows = list(rows)
    if not rows:
        return "(no rows)"
    columns = list(columns or rows[0].keys())
    lines = ["| " + " | ".join(columns) + " |", "|" + "|".join("---" for _ in columns) + "|"]
    for row in rows:
        lines.append("| " + " | ".join(_cell(row.get(c), digits) for c in columns) + " |")
    return "\n".join(lines)


def save_table(rows: Sequence[dict], name: str, directory: str | os.PathLike | None = None) -> Path | None:
    """Writes rows as DIR/name.csv, DIR = `directory` or $STORM_JAX_NOTEBOOK_OUTPUT; returns the path,
    or None (nothing written) when neither is set."""
    directory = directory or os.environ.get(OUTPUT_ENV)
    if not directory:
        return None
    rows = list(rows)
    path = Path(directory) / f"{name}.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    columns = list(dict.fromkeys(key for row in rows for key in row))
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)
    return path
