"""PNG plots of any :class:`~phev_ocp.results.Result` (DP, NLP, ECMS ...).

``plot_result(result, out_dir)`` draws, from the standard trajectory columns:

* ``soc.png`` -- SoC over time,
* ``fuel.png`` -- cumulative fuel over time,
* ``gear_engine.png`` -- gear and engine status over time,
* ``bsfc.png`` -- engine operating points on the BSFC map.  The map is the model's own
  ``components.fuel_map`` CasADi Function evaluated on a grid (one batched call), never a
  re-implementation.

matplotlib is imported inside the functions (Agg backend), and every file is written to a
temporary name and renamed.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt(headless: bool = True):
    import matplotlib

    if headless:  # files only: no display needed (a notebook keeps its own backend)
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save_png(fig, path: Path) -> Path:
    """Lay out, write atomically (temporary file in the same folder, then rename), close."""
    from .fileio import atomic_write

    fig.tight_layout()
    try:
        return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    finally:
        _plt().close(fig)


def _time_axes(ax, ylabel: str, title: str) -> None:
    """Labels and grid of a plot against time."""
    ax.set_xlabel("time [s]")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)


def _title(result) -> str:
    s = result.summary
    fuel = s.get("fuel_l")
    extra = f", {fuel:.3f} L" if isinstance(fuel, (int, float)) else ""
    return f"{result.cycle} / {result.model} / {result.method} ({result.status}{extra})"


def bsfc_grid(model, n_speed: int = 80, n_torque: int = 80):
    """BSFC [g/kWh] of the model's fuel map on a (speed, torque) grid below full load.

    Returns ``(speed_rpm, torque_nm, bsfc, full_load_nm)``; points above full load are NaN.
    """
    comp = model.components
    eng = model.params.engine
    fl = eng.full_load_torque_nm
    rpm = np.linspace(max(float(eng.idle_speed_rpm), float(fl.x[0])), float(fl.x[-1]), n_speed)
    w = rpm * np.pi / 30.0
    tmax = np.asarray(comp.engine_max_torque.map(w.size)(w)).ravel()
    tq = np.linspace(max(tmax.max() * 0.02, 1.0), tmax.max(), n_torque)
    W, T = np.meshgrid(w, tq)
    flow = np.asarray(comp.fuel_map.map(W.size)(W.ravel(), T.ravel())).reshape(W.shape)  # kg/s
    power_kw = W * T / 1e3
    with np.errstate(divide="ignore", invalid="ignore"):
        bsfc = flow * 3.6e6 / power_kw  # g/kWh
    bsfc[T > np.interp(W, w, tmax)] = np.nan
    bsfc[(bsfc <= 0) | ~np.isfinite(bsfc)] = np.nan
    return rpm, tq, bsfc, tmax


def plot_result(result, out_dir=None, model=None) -> list:
    """The standard plots of ``result``: PNG files in ``out_dir``, or figures.

    Parameters
    ----------
    result : Result
        Any result whose trajectory has the standard columns (missing columns skip a plot).
    out_dir : str or Path, optional
        Write ``soc.png``, ``fuel.png``, ``gear_engine.png`` and ``bsfc.png`` there and return
        their paths.  Without it, return the matplotlib figures (for a notebook).
    model : Model, optional
        For the BSFC map; default: the built-in model named by ``result.model``.
    """
    out = None if out_dir is None else Path(out_dir)
    plt = _plt(headless=out is not None)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    tr = result.trajectory
    if not tr or "time_s" not in tr:
        return []
    t = np.asarray(tr["time_s"], dtype=float)
    written: list = []
    title = _title(result)

    def _save(fig, name: str):  # a file, or the figure itself without out_dir
        if out is None:
            fig.tight_layout()
            return fig
        return _save_png(fig, out / name)

    if "soc" in tr:
        fig, ax = plt.subplots(figsize=(9, 3.6))
        ax.plot(t, np.asarray(tr["soc"]) * 100.0, lw=1.2)
        tgt = result.summary.get("soc_target")
        if isinstance(tgt, (int, float)):
            ax.axhline(tgt * 100.0, color="k", ls="--", lw=0.8, label="SoC target")
            ax.legend(loc="best")
        _time_axes(ax, "SoC [%]", title)
        written.append(_save(fig, "soc.png"))

    if "fuel_g" in tr:
        fig, ax = plt.subplots(figsize=(9, 3.6))
        ax.plot(t, np.cumsum(np.asarray(tr["fuel_g"], dtype=float)), lw=1.2, color="C3")
        _time_axes(ax, "cumulative fuel [g]", title)
        written.append(_save(fig, "fuel.png"))

    if "gear" in tr and "engine_on" in tr:
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 4.8), sharex=True,
                                     gridspec_kw={"height_ratios": [3, 1]})
        a1.step(t, tr["gear"], where="post", lw=1.0)
        a1.set_ylabel("gear [-]")
        a1.set_title(title)
        a1.grid(alpha=0.3)
        if "speed_kmh" in tr:
            a1b = a1.twinx()
            a1b.plot(t, tr["speed_kmh"], color="0.6", lw=0.8)
            a1b.set_ylabel("speed [km/h]", color="0.4")
        a2.step(t, np.rint(np.asarray(tr["engine_on"], dtype=float)), where="post", color="C1", lw=1.0)
        a2.set_ylabel("engine on")
        a2.set_yticks([0, 1])
        a2.set_xlabel("time [s]")
        a2.grid(alpha=0.3)
        written.append(_save(fig, "gear_engine.png"))

    if "engine_speed_rpm" in tr and "engine_torque_nm" in tr:
        try:
            if model is None:
                from .models import build_model

                model = build_model(result.model)
            rpm, tq, bsfc, tmax = bsfc_grid(model)
        except Exception:  # a result of an unknown model: skip the map, keep the points
            rpm = None
        fig, ax = plt.subplots(figsize=(7.5, 5.2))
        if rpm is not None:
            lv = np.nanpercentile(bsfc, [0.5, 3, 8, 15, 25, 40, 60, 80])
            lv = np.unique(np.round(lv))
            cs = ax.contour(rpm, tq, bsfc, levels=lv, colors="0.45", linewidths=0.8)
            ax.clabel(cs, fmt="%.0f", fontsize=7)
            ax.plot(rpm, tmax, "k-", lw=1.2, label="full load")
        on = np.rint(np.asarray(tr.get("engine_on", np.ones_like(t)), dtype=float)) > 0
        ax.scatter(np.asarray(tr["engine_speed_rpm"])[on], np.asarray(tr["engine_torque_nm"])[on], s=8,
                   color="C3", alpha=0.6, label=f"operating points ({int(on.sum())} s)")
        ax.set_xlabel("engine speed [rpm]")
        ax.set_ylabel("engine torque [N m]")
        ax.set_title("BSFC [g/kWh] -- " + title, fontsize=9)
        ax.legend(loc="lower right", fontsize=8)
        ax.grid(alpha=0.3)
        written.append(_save(fig, "bsfc.png"))
    return written
