"""Plain-text line plots for the terminal (no colour needed, readable over SSH)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

MARKERS = "*o+x#%@"


def line_plot(
    series: dict[str, tuple[Sequence[float], Sequence[float]]],
    *,
    width: int = 72,
    height: int = 16,
    x_label: str = "",
    y_label: str = "",
    log_y: bool = False,
) -> str:
    """Draw each (x, y) series with its own marker; returns the plot as text no wider
    than ``width`` columns."""
    if not series:
        return "(nothing to plot)"
    xs = [np.asarray(x, dtype=float) for x, _ in series.values()]
    ys = [np.asarray(y, dtype=float) for _, y in series.values()]
    if log_y:
        ys = [np.log10(np.maximum(y, 1e-300)) for y in ys]
    finite = [y[np.isfinite(y)] for y in ys]
    if not any(len(f) for f in finite):
        return "(no finite values to plot)"
    x_lo = min(float(x.min()) for x in xs if len(x))
    x_hi = max(float(x.max()) for x in xs if len(x))
    y_lo = min(float(f.min()) for f in finite if len(f))
    y_hi = max(float(f.max()) for f in finite if len(f))
    if y_hi == y_lo:
        y_hi, y_lo = y_hi + 1.0, y_lo - 1.0
    if x_hi == x_lo:
        x_hi = x_lo + 1.0

    def fmt(v: float) -> str:
        return f"{10.0**v:.1e}" if log_y else f"{v:.3g}"

    top, bottom = fmt(y_hi), fmt(y_lo)
    pad = max(len(top), len(bottom))
    width = max(10, width - pad - 2)
    grid = [[" "] * width for _ in range(height)]
    for (x, y), mark in zip(zip(xs, ys, strict=True), MARKERS, strict=False):
        ok = np.isfinite(y)
        cols = np.clip(
            ((x[ok] - x_lo) / (x_hi - x_lo) * (width - 1)).round().astype(int), 0, width - 1
        )
        rows = np.clip(
            ((y_hi - y[ok]) / (y_hi - y_lo) * (height - 1)).round().astype(int), 0, height - 1
        )
        for r, c in zip(rows, cols, strict=True):
            grid[r][c] = mark

    lines = [y_label] if y_label else []
    for i, row in enumerate(grid):
        label = top if i == 0 else bottom if i == height - 1 else ""
        lines.append(f"{label.rjust(pad)} |{''.join(row)}")
    lines.append(" " * pad + " +" + "-" * width)
    left, right = f"{x_lo:.3g}", f"{x_hi:.3g}"
    lines.append(" " * (pad + 2) + left + right.rjust(width - len(left)))
    if x_label:
        lines.append(" " * (pad + 2) + x_label.center(width))
    legend = "   ".join(f"{m} {name}" for name, m in zip(series, MARKERS, strict=False))
    lines.append(" " * (pad + 2) + legend)
    return "\n".join(lines)
