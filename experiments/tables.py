"""Tables: cells from outcomes (means over seeds, failures, n/a), written as markdown and CSV."""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

from experiments.paper import NOT_AVAILABLE


@dataclass
class Table:
    """columns: header cells; rows: lists of cells (strings); notes: lines above the table
    (markdown only); footnotes: lines below it."""

    title: str
    columns: list[str]
    rows: list[list[str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    footnotes: list[str] = field(default_factory=list)
    slug: str = ""  # the CSV is <name>_<slug>.csv (<name>.csv when empty)

    def markdown(self) -> str:
        def esc(c):
            return str(c).replace("|", "/")

        lines = [f"## {self.title}", ""]
        lines += [f"> {n}" for n in self.notes]
        if self.notes:
            lines.append("")
        lines.append("| " + " | ".join(esc(c) for c in self.columns) + " |")
        lines.append("|" + "|".join("---" for _ in self.columns) + "|")
        lines += ["| " + " | ".join(esc(c) for c in row) + " |" for row in self.rows]
        if self.footnotes:
            lines += [""] + self.footnotes
        return "\n".join(lines) + "\n"

    def write_csv(self, path: str | Path) -> Path:
        path = Path(path)
        with path.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(self.columns)
            w.writerows(self.rows)
        return path


def write_tables(out_dir: str | Path, name: str, tables: list[Table], preamble: list[str] = ()) -> list[Path]:
    """OUT/<name>.md (the preamble and every table) and one CSV per table (OUT/<name>.csv, or
    OUT/<name>_<slug>.csv for a table with a slug). -> the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md = out / f"{name}.md"
    md.write_text("\n".join(list(preamble) + [""] + [t.markdown() for t in tables]))
    paths = [md]
    for t in tables:
        paths.append(t.write_csv(out / (f"{name}_{t.slug}.csv" if t.slug else f"{name}.csv")))
    return paths


def number(x: float | None, digits: int = 2) -> str:
    return NOT_AVAILABLE if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def values(outcomes, metric) -> tuple[list[float], list[str], int]:
    """(the metric's values of the ok outcomes, the failed outcomes' errors, ok outcomes
    without the metric). metric: a key of the metrics or a function metrics -> value / None."""
    vals, errors, missing = [], [], 0
    for o in outcomes:
        if not o.ok:
            errors.append(o.error)
            continue
        v = metric(o.metrics) if callable(metric) else o.metrics.get(metric)
        if v is None:
            missing += 1
        else:
            vals.append(float(v))
    return vals, errors, missing


def cell(outcomes, metric, digits: int = 2, missing_note: str = "no GT") -> tuple[str, float | None]:
    """The cell of one (sequence, variant) over its seeds, and its number (None: no number).
    All failed: ``failed: <error>``; some failed: ``<mean> (k of n failed)``; ok without the
    metric: ``n/a (<missing_note>)``."""
    if not outcomes:
        return NOT_AVAILABLE, None
    vals, errors, missing = values(outcomes, metric)
    if not vals:
        if errors:
            return f"failed: {errors[0]}", None
        return f"{NOT_AVAILABLE} ({missing_note})", None
    mean = sum(vals) / len(vals)
    text = number(mean, digits)
    if len(vals) > 1:
        sd = math.sqrt(sum((v - mean) ** 2 for v in vals) / (len(vals) - 1))
        text += f" ± {sd:.{digits}f}"
    if errors:
        text += f" ({len(errors)} of {len(outcomes)} failed)"
    return text, mean


def average(nums: list[float | None], digits: int = 2) -> str:
    """Mean of the numbers of a row; ``(k of n)`` when some cells have none."""
    have = [v for v in nums if v is not None]
    if not have:
        return NOT_AVAILABLE
    text = number(sum(have) / len(have), digits)
    return text if len(have) == len(nums) else f"{text} ({len(have)} of {len(nums)})"
