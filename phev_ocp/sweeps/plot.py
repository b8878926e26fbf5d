"""A figure from a sweep's ``summary.csv``: one result column against one axis, a line per
combination of the other axes."""
from __future__ import annotations

import csv
from pathlib import Path
from typing import Sequence

from ..errors import InputError


def _num(text: str):
    try:
        return float(text)
    except ValueError:
        return None


def plot_summary(summary: str | Path, x: str, y: str = "fuel_l", by: Sequence[str] | None = None,
                 out: str | Path | None = None, title: str | None = None, relative: bool = False):
    """Plot column ``y`` of ``summary.csv`` against axis ``x``, one line per value of ``by``.

    Parameters
    ----------
    summary : path
        A sweep's ``summary.csv``.
    x : str
        An axis key (a column of the summary), numeric or not.
    y : str
        A result column (``fuel_l``, ``soc_final_reached``, ``n_engine_on`` ...).
    by : list of str, optional
        Axis keys that tell the lines apart; default: every other axis.
    out : path, optional
        Write the figure as a PNG there (returns the path); otherwise return the figure.
    title : str, optional
    relative : bool
        Plot each line's change from its first point, in %, instead of ``y`` itself (small effects
        on lines of very different size).

    Only runs with status ``ok`` are drawn.
    """
    import matplotlib

    if out is not None:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(summary)
    rows = list(csv.DictReader(path.open()))
    cols = list(rows[0]) if rows else []
    for name, val in (("x", x), ("y", y)):
        if val not in cols:
            raise InputError(str(path), name, val, "a column of the summary: " + ", ".join(cols))
    axes = cols[1:cols.index("status")]
    by = [k for k in axes if k != x] if by is None else list(by)
    for k in by:
        if k not in axes:
            raise InputError(str(path), "by", k, "axis columns: " + ", ".join(axes))
    xs_all = [r[x] for r in rows]
    numeric = all(_num(v) is not None for v in xs_all)
    order = sorted(set(xs_all), key=_num) if numeric else list(dict.fromkeys(xs_all))
    groups: dict[tuple, list] = {}
    for r in rows:
        if r["status"] == "ok" and _num(r[y]) is not None:
            groups.setdefault(tuple(r[k] for k in by), []).append(r)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for label, rs in groups.items():
        rs = sorted(rs, key=lambda r: order.index(r[x]))
        px = [_num(r[x]) if numeric else order.index(r[x]) for r in rs]
        py = [_num(r[y]) for r in rs]
        if relative:
            py = [100.0 * (v / py[0] - 1.0) if py[0] else float("nan") for v in py]
        ax.plot(px, py, marker="o", label=", ".join(f"{k}={v}" for k, v in zip(by, label)))
    if not numeric:
        ax.set_xticks(range(len(order)), order)
    ax.set_xlabel(x)
    ax.set_ylabel(f"{y}: change from the first point, %" if relative else y)
    ax.grid(True, alpha=0.3)
    if groups and by:
        ax.legend(fontsize=8)
    ax.set_title(title or f"{y} over {x} ({path.parent.name}/{path.name})")
    fig.tight_layout()
    if out is None:
        return fig
    from ..fileio import atomic_write

    atomic_write(Path(out), lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
    return Path(out)
