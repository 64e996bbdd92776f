"""Figures of calibrations and studies, as PNG bytes (matplotlib's Agg canvas, no pyplot state).

matplotlib is imported inside :func:`_figure`, only when a figure is drawn: the library works
without it (the ``plot`` extra).
"""

from __future__ import annotations

import io as _io
from collections.abc import Mapping, Sequence

import numpy as np

from ..errors import UsageError
from ..geometry import Geometry

__all__ = ["convergence_figure", "geometry_3d_figure", "plan_figure", "poses_figure", "residuals_figure"]

#: Resolution of every figure: small PNGs (tens of kB) that stay sharp in a browser.
DPI = 90

#: Marker and colour per role of a geometry in the geometry figures.
_STYLES = {"truth": ("o", "#2b8a3e"), "start": ("x", "#c92a2a"), "calibrated": ("+", "#1864ab")}
_METHOD_COLOURS = {"ml": "#1864ab", "paper": "#e67700"}


def _figure(width: float, height: float):
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise UsageError("plots need matplotlib: pip install 'hexcal[plot]'") from None
    figure = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(figure)
    return figure


def _png(figure) -> bytes:
    buffer = _io.BytesIO()
    figure.savefig(buffer, format="png", dpi=DPI)
    return buffer.getvalue()


def _style(label: str) -> tuple[str, str]:
    for role, style in _STYLES.items():
        if role in label:
            return style
    return ".", "#495057"


def convergence_figure(panels: Sequence[tuple[str, Mapping[str, np.ndarray]]]) -> bytes:
    """Cost against iteration (log scale), one panel per calibration, one line per method (Fig. 7).

    Parameters
    ----------
    panels : sequence of (title, {label: history})
        ``history``: the cost at the start and after each iteration (``CalibrationResult.history``).

    Returns
    -------
    bytes
        A PNG image.
    """
    figure = _figure(4.0 * len(panels), 3.2)
    axes = figure.subplots(1, len(panels), squeeze=False)[0]
    for axis, (title, histories) in zip(axes, panels, strict=True):
        for label, history in histories.items():
            history = np.asarray(history, dtype=float)
            colour = _METHOD_COLOURS.get(label.split()[0])
            axis.semilogy(np.arange(len(history)), np.clip(history, 1e-300, None), marker=".", label=label,
                          color=colour)
        axis.set(title=title, xlabel="iteration", ylabel="cost (½ Σ weighted residual²)")
        axis.grid(True, which="both", alpha=0.3)
        axis.legend()
    return _png(figure)


def poses_figure(series: Mapping[str, Sequence[Mapping]]) -> bytes:
    """Mean and maximum joint error against the number of poses, per method (Fig. 8).

    Parameters
    ----------
    series : {method: rows}
        Rows with ``poses``, ``mean_error_mm``, ``max_error_mm`` (averaged over subsets) and
        ``worst_max_error_mm``.

    Returns
    -------
    bytes
        A PNG image.
    """
    figure = _figure(6.0, 3.6)
    axis = figure.subplots()
    for method, rows in series.items():
        colour = _METHOD_COLOURS.get(method)
        poses = [row["poses"] for row in rows]
        axis.plot(poses, [row["mean_error_mm"] for row in rows], "o-", color=colour, label=f"{method}: mean")
        axis.plot(poses, [row["max_error_mm"] for row in rows], "s--", color=colour, label=f"{method}: max")
        axis.plot(poses, [row["worst_max_error_mm"] for row in rows], "v:", color=colour, alpha=0.6,
                  label=f"{method}: worst subset's max")
    axis.set(xlabel="number of poses", ylabel="joint error vs truth (mm)", yscale="log",
             title="Influence of the number of poses (36 parameters)")
    axis.grid(True, which="both", alpha=0.3)
    axis.legend(fontsize="small")
    return _png(figure)


def plan_figure(panels: Sequence[tuple[str, Mapping[str, Geometry]]]) -> bytes:
    """Plan view (XY, base frame at the zero pose) of base joints, platform joints and targets.

    Parameters
    ----------
    panels : sequence of (title, {label: geometry})
        Labels containing ``truth``, ``start`` or ``calibrated`` get that role's marker.

    Returns
    -------
    bytes
        A PNG image.
    """
    figure = _figure(4.2 * len(panels), 4.2)
    axes = figure.subplots(1, len(panels), squeeze=False)[0]
    for axis, (title, geometries) in zip(axes, panels, strict=True):
        for label, geometry in geometries.items():
            marker, colour = _style(label)
            for points, what, size in ((geometry.base_joints, "F", 70), (geometry.platform_joints, "M", 40),
                                       (geometry.sensor_base_points, "T", 25)):
                axis.scatter(points[:, 0], points[:, 1], marker=marker, s=size, color=colour,
                             label=f"{label} {what}", alpha=0.85)
            axis.add_patch(_outline(geometry.base_joints, colour))
        units = next(iter(geometries.values())).units
        axis.set(title=title, xlabel=f"x ({units})", ylabel=f"y ({units})", aspect="equal")
        axis.grid(True, alpha=0.3)
    axes[0].legend(fontsize="x-small", ncol=2, loc="lower left")
    return _png(figure)


def _outline(points: np.ndarray, colour: str):
    from matplotlib.patches import Polygon

    return Polygon(points[:, :2], closed=True, fill=False, edgecolor=colour, linewidth=0.8, alpha=0.5)


def geometry_3d_figure(geometries: Mapping[str, Geometry]) -> bytes:
    """3D view at the zero pose: limbs from base joints to platform joints, and the distance sensors.

    Parameters
    ----------
    geometries : {label: geometry}
        Labels containing ``truth``, ``start`` or ``calibrated`` get that role's colour.

    Returns
    -------
    bytes
        A PNG image.
    """
    figure = _figure(6.0, 5.0)
    axis = figure.add_subplot(projection="3d")
    for label, geometry in geometries.items():
        marker, colour = _style(label)
        base, platform = geometry.base_joints, geometry.platform_joints
        for k in range(len(base)):
            axis.plot(*np.stack([base[k], platform[k]]).T, color=colour, linewidth=1.2,
                      label=label if k == 0 else None)
        for ring in (base, platform):
            closed = np.vstack([ring, ring[:1]])
            axis.plot(*closed.T, color=colour, linewidth=0.6, alpha=0.6)
        for s, t in zip(geometry.sensor_platform_points, geometry.sensor_base_points, strict=True):
            axis.plot(*np.stack([t, s]).T, color=colour, linestyle=":", linewidth=1.0)
        axis.scatter(*base.T, marker=marker, color=colour, s=25)
    units = next(iter(geometries.values())).units
    axis.set(xlabel=f"x ({units})", ylabel=f"y ({units})", zlabel=f"z ({units})",
             title="Geometry at the zero pose (dotted: sensors)")
    axis.legend(fontsize="small")
    return _png(figure)


def residuals_figure(panels: Sequence[tuple[str, Sequence[str], np.ndarray, float]]) -> bytes:
    """Box plot of the residuals per equation (encoders and sensors), one panel per calibration.

    Parameters
    ----------
    panels : sequence of (title, names, residuals, scale)
        ``residuals`` (n, m) in length units with NaN for missing readings (``CalibrationResult.residuals``),
        ``names`` its m column names, ``scale`` the factor to micrometres.

    Returns
    -------
    bytes
        A PNG image.
    """
    figure = _figure(max(4.5, 0.55 * max(len(p[1]) for p in panels)) * len(panels) / 1.4, 3.4)
    axes = figure.subplots(1, len(panels), squeeze=False)[0]
    for axis, (title, names, residuals, scale) in zip(axes, panels, strict=True):
        columns = [residuals[:, k][~np.isnan(residuals[:, k])] * scale for k in range(len(names))]
        axis.boxplot(columns, tick_labels=list(names), showfliers=True, flierprops={"markersize": 2})
        axis.axhline(0.0, color="#868e96", linewidth=0.6)
        axis.set(title=title, ylabel="residual (µm)")
        axis.tick_params(axis="x", labelrotation=45, labelsize="small")
        axis.grid(True, axis="y", alpha=0.3)
    return _png(figure)
