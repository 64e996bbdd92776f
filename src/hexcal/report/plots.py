"""Figures of calibrations and studies, as PNG bytes (matplotlib's Agg canvas, no pyplot state).

Every figure is :data:`WIDTH` inches wide at :data:`DPI`: the page shows it at its natural size
(:data:`WIDTH` × :data:`DPI` = 1200 px, the page's column), so a 10 pt label reads as 10 pt. Panels
are laid out inside that width, not side by side beyond it.

matplotlib is imported inside :func:`_figure`, only when a figure is drawn: the library works
without it (the ``plot`` extra).
"""

from __future__ import annotations

import io as _io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..errors import UsageError
from ..geometry import Geometry

__all__ = ["DPI", "WIDTH", "PlanView", "ResidualPanel", "convergence_figure", "corrections_figure",
           "geometry_3d_figure", "magnification", "plan_figure", "poses_figure", "require_matplotlib",
           "residuals_by_pose_figure", "residuals_figure"]

#: Resolution of every figure (pixels per inch).
DPI = 100

#: Width of every figure (inches): WIDTH × DPI pixels, the page's column width.
WIDTH = 12.0

#: Marker and colour per role of a geometry in the geometry figures.
_STYLES = {"truth": ("o", "#2b8a3e"), "start": ("x", "#c92a2a"), "calibrated": ("+", "#1864ab")}
_METHOD_COLOURS = {"ml": "#1864ab", "paper": "#e67700"}

#: The largest magnified arrow of a plan view spans about this fraction of the panel.
_ARROW_FRACTION = 0.15

_NO_MATPLOTLIB = "plots need matplotlib: pip install 'hexcal[plot]'"


def require_matplotlib() -> None:
    """Raise UsageError (with the pip command) when matplotlib is missing: call it before any work."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise UsageError(_NO_MATPLOTLIB) from None


def _figure(height: float, layout: str | None = "constrained"):
    """A figure :data:`WIDTH` wide; ``layout=None`` for figures that place their axes themselves."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise UsageError(_NO_MATPLOTLIB) from None
    figure = Figure(figsize=(WIDTH, height), dpi=DPI, layout=layout)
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


def _integer_ticks(axis) -> None:
    from matplotlib.ticker import MaxNLocator

    axis.xaxis.set_major_locator(MaxNLocator(integer=True))


def convergence_figure(panels: Sequence[tuple[str, Mapping[str, np.ndarray]]]) -> bytes:
    """Cost against iteration (log scale), one panel per calibration, one line per method (Fig. 7).

    Parameters
    ----------
    panels : sequence of (title, {label: history})
        ``history``: the cost at the start and after each iteration (``CalibrationResult.history``).

    Returns
    -------
    bytes
        A PNG image, iterations on integer ticks.
    """
    figure = _figure(4.0)
    axes = figure.subplots(1, len(panels), squeeze=False)[0]
    for axis, (title, histories) in zip(axes, panels, strict=True):
        for label, history in histories.items():
            history = np.asarray(history, dtype=float)
            colour = _METHOD_COLOURS.get(label.split()[0])
            axis.semilogy(np.arange(len(history)), np.clip(history, 1e-300, None), marker=".", label=label,
                          color=colour)
        axis.set(title=title, xlabel="iteration", ylabel="cost (½ Σ weighted residual²)")
        _integer_ticks(axis)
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
    figure = _figure(4.8)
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
    axis.legend()
    return _png(figure)


def magnification(corrections: np.ndarray, span: float) -> float:
    """The factor of a plan view's arrows: a round number (1, 2, 5 × 10^k, at least 1).

    The largest correction, magnified, spans about 15 % of the panel; corrections already that large
    are drawn to scale (factor 1).

    Parameters
    ----------
    corrections : numpy.ndarray, shape (k, 2)
        The in-plane corrections, length units.
    span : float
        The panel's extent, same units.

    Examples
    --------
    >>> magnification(np.array([[0.3, 0.4]]), 300.0)    # 0.5 -> 45: x 50 would give 25
    50.0
    >>> magnification(np.array([[60.0, 0.0]]), 300.0), magnification(np.zeros((2, 2)), 300.0)
    (1.0, 1.0)
    """
    largest = float(np.max(np.linalg.norm(corrections, axis=-1), initial=0.0))
    if largest == 0.0 or not math.isfinite(largest):
        return 1.0
    wanted = _ARROW_FRACTION * span / largest
    if wanted <= 1.0:
        return 1.0
    decade = 10.0 ** math.floor(math.log10(wanted))
    return max(step * decade for step in (1.0, 2.0, 5.0) if step * decade <= wanted)


@dataclass(frozen=True)
class PlanView:
    """One row of a plan figure: the base frame (base joints F, targets T) and the platform frame
    (platform joints M, sensor points S), with an arrow from each point of ``reference`` to the same
    point of ``moved``, magnified by a round factor stated in the panel's title.

    Attributes
    ----------
    title : str
    reference, moved : (label, Geometry)
        The arrows start at ``reference``'s points and point to ``moved``'s. Labels containing
        ``truth``, ``start`` or ``calibrated`` get that role's marker.
    arrows : str
        What the arrows are, for the title ("correction", "error").
    context : {label: Geometry}
        Further geometries drawn as faint markers only.
    """

    title: str
    reference: tuple[str, Geometry]
    moved: tuple[str, Geometry]
    arrows: str = "correction"
    context: Mapping[str, Geometry] = field(default_factory=dict)


def _plan_points(geometry: Geometry, frame: str) -> list[tuple[str, np.ndarray]]:
    """``(prefix, points (k, 3))`` drawn in a frame: joints, then the distance sensors' ends."""
    if frame == "base":
        return [("F", geometry.base_joints), ("T", geometry.sensor_base_points)]
    return [("M", geometry.platform_joints), ("S", geometry.sensor_platform_points)]


def _point_labels(geometry: Geometry, prefix: str, count: int) -> list[str]:
    if prefix in ("F", "M"):
        return [f"{prefix}{i + 1}" for i in range(count)]
    return [f"{prefix} {name}" for name in geometry.sensor_names]


def _plan_panel(axis, view: PlanView, frame: str) -> None:
    (reference_label, reference), (moved_label, moved) = view.reference, view.moved
    groups = list(zip(_plan_points(reference, frame), _plan_points(moved, frame), strict=True))
    everything = np.vstack([p for (_, p), _ in groups] + [p for _, (_, p) in groups])
    span = float(np.ptp(everything[:, 0]) + np.ptp(everything[:, 1])) / 2 or 1.0
    deltas = np.vstack([(after - before)[:, :2] for (_, before), (_, after) in groups])
    factor = magnification(deltas, span)
    centre = everything[:, :2].mean(axis=0)
    for label, geometry in view.context.items():
        marker, colour = _style(label)
        for _, points in _plan_points(geometry, frame):
            axis.scatter(points[:, 0], points[:, 1], marker=marker, s=30, color=colour, alpha=0.35,
                         label=f"{label}")
    for (prefix, before), (_, after) in groups:
        if not len(before):
            continue
        size = 80 if prefix in ("F", "M") else 40
        for label, points in ((reference_label, before), (moved_label, after)):
            marker, colour = _style(label)
            axis.scatter(points[:, 0], points[:, 1], marker=marker, s=size, color=colour, label=label)
        change = (after - before)[:, :2] * factor
        axis.quiver(before[:, 0], before[:, 1], change[:, 0], change[:, 1], angles="xy", scale_units="xy",
                    scale=1.0, color="#212529", width=0.004, zorder=3)
        outward = before[:, :2] - centre
        outward /= np.maximum(np.linalg.norm(outward, axis=1, keepdims=True), 1e-12)
        for name, point, direction in zip(_point_labels(reference, prefix, len(before)), before[:, :2], outward,
                                          strict=True):
            axis.annotate(name, point, xytext=12 * direction, textcoords="offset points", ha="center",
                          va="center", fontsize="small", color="#495057")
    if not np.any(deltas):
        scale = f"none (no {view.arrows})"
    else:
        scale = f"{view.arrows} × {factor:g}" if factor > 1 else f"{view.arrows} to scale"
    units = reference.units
    name = "base frame: joints F, targets T" if frame == "base" else "platform frame: joints M, sensor points S"
    axis.set(title=f"{view.title}\n{name}\narrows: {scale}", xlabel=f"x ({units})", ylabel=f"y ({units})",
             aspect="equal")
    axis.margins(0.12)
    axis.grid(True, alpha=0.3)
    handles, labels = axis.get_legend_handles_labels()
    unique = dict(zip(labels, handles, strict=True))
    axis.legend(unique.values(), unique.keys(), fontsize="small", loc="best")


def plan_figure(views: Sequence[PlanView]) -> bytes:
    """Plan views (XY), one row per :class:`PlanView`: its base frame left, its platform frame right.

    The platform frame is drawn at the zero pose (where it coincides with the base frame). Arrows
    show the in-plane part of each point's change, magnified (the factor is in the panel's title);
    each joint is labelled (F1 … F6, M1 … M6), each sensor end by its sensor.

    Returns
    -------
    bytes
        A PNG image.
    """
    figure = _figure(6.2 * len(views))
    axes = figure.subplots(len(views), 2, squeeze=False)
    for row, view in zip(axes, views, strict=True):
        _plan_panel(row[0], view, "base")
        _plan_panel(row[1], view, "platform")
    return _png(figure)


def corrections_figure(panels: Sequence[tuple[str, Sequence[str], np.ndarray, np.ndarray, str]],
                       bars: str = "change") -> bytes:
    """Bars of each point's change (3D length, log scale) beside its standard deviation.

    Parameters
    ----------
    panels : sequence of (title, names, changes, sigmas, ylabel)
        One panel per calibration: ``changes`` (k,) the length of each point's change, ``sigmas`` (k,)
        the root-sum-square of its coordinates' std, both in the unit named by ``ylabel``.
    bars : str
        What the bars are, for the legend ("change", "error").

    Returns
    -------
    bytes
        A PNG image.
    """
    figure = _figure(3.6 * len(panels))
    axes = figure.subplots(len(panels), 1, squeeze=False)[:, 0]
    for axis, (title, names, changes, sigmas, ylabel) in zip(axes, panels, strict=True):
        if not len(names):
            axis.set_axis_off()
            axis.set_title(title)
            axis.text(0.5, 0.5, "no joint or sensor point was free", ha="center", va="center", transform=axis.transAxes)
            continue
        positions = np.arange(len(names))
        positive = np.concatenate([changes[changes > 0], sigmas[sigmas > 0]])
        floor = float(np.min(positive)) / 3 if positive.size else 1e-6
        axis.bar(positions, np.maximum(changes, floor), color="#74c0fc", edgecolor="#1864ab", label=f"|{bars}|")
        shown = sigmas > 0
        axis.scatter(positions[shown], sigmas[shown], marker="_", s=400, linewidths=2.5, color="#c92a2a",
                     zorder=3, label="σ (root-sum-square of x, y, z)")
        axis.set(title=title, ylabel=ylabel, yscale="log", xticks=positions)
        axis.set_xticklabels(names, rotation=45 if len(names) > 24 else 0, fontsize="small")
        axis.set_xlim(-0.6, len(names) - 0.4)
        axis.grid(True, axis="y", which="both", alpha=0.3)
        axis.legend(fontsize="small", loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2, frameon=False)
    return _png(figure)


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
    figure = _figure(6.0)
    units = next(iter(geometries.values())).units
    for position, (elevation, azimuth, view) in enumerate(((25, -60, "oblique"), (0, -90, "from the front (-y)")),
                                                          start=1):
        axis = figure.add_subplot(1, 2, position, projection="3d")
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
        axis.view_init(elev=elevation, azim=azimuth)
        axis.set(xlabel=f"x ({units})", ylabel=f"y ({units})", zlabel=f"z ({units})",
                 title=f"Geometry at the zero pose, {view} (dotted: sensors)")
    axis.set(yticks=[], ylabel="")  # seen edge-on from the front, the y axis is a point
    axis.legend()
    return _png(figure)


@dataclass(frozen=True)
class ResidualPanel:
    """Residuals of one calibration, already in the unit they are shown in.

    Attributes
    ----------
    title : str
    names : sequence of str
        The m equations (``l1`` … ``l6``, sensors, tracker components).
    values : numpy.ndarray, shape (n, m)
        Predicted minus measured per pose and equation, NaN where the reading was missing.
    sigmas : numpy.ndarray, shape (m,)
        The σ assumed for each equation, same unit.
    unit : str
        The unit of ``values`` and ``sigmas`` ("µm", "mdeg").
    """

    title: str
    names: Sequence[str]
    values: np.ndarray
    sigmas: np.ndarray
    unit: str


def residuals_figure(panels: Sequence[ResidualPanel]) -> bytes:
    """Box plot of the residuals per equation (encoders, sensors, trackers), one row per panel.

    Returns
    -------
    bytes
        A PNG image.
    """
    figure = _figure(3.8 * len(panels))
    axes = figure.subplots(len(panels), 1, squeeze=False)[:, 0]
    for axis, panel in zip(axes, panels, strict=True):
        columns = [column[~np.isnan(column)] for column in panel.values.T]
        axis.boxplot(columns, tick_labels=list(panel.names), showfliers=True, flierprops={"markersize": 2})
        axis.axhline(0.0, color="#868e96", linewidth=0.6)
        axis.set(title=panel.title, ylabel=f"residual ({panel.unit})")
        axis.tick_params(axis="x", labelrotation=45 if len(panel.names) > 16 else 0)
        axis.grid(True, axis="y", alpha=0.3)
    return _png(figure)


def residuals_by_pose_figure(panel: ResidualPanel) -> bytes:
    """Residual against pose, one strip per equation, with the ±2σ band assumed for it.

    A model error shows as structure along the pose sequence (a trend within each motor's sweep, a
    step between sessions) where noise is a flat band.

    Returns
    -------
    bytes
        A PNG image.
    """
    count = len(panel.names)
    height = 0.9 + 1.05 * count
    figure = _figure(height, layout=None)  # many strips: a fixed layout is much faster than a solved one
    figure.subplots_adjust(left=0.1, right=0.98, top=1 - 0.45 / height, bottom=0.5 / height, hspace=0.12)
    axes = figure.subplots(count, 1, sharex=True, squeeze=False)[:, 0]
    rows = np.arange(1, len(panel.values) + 1)
    for k, (axis, name) in enumerate(zip(axes, panel.names, strict=True)):
        column = panel.values[:, k]
        axis.plot(rows, column, ".", markersize=3, color="#1864ab")
        band = 2.0 * float(panel.sigmas[k])
        axis.axhspan(-band, band, color="#adb5bd", alpha=0.25, linewidth=0)
        axis.axhline(0.0, color="#868e96", linewidth=0.6)
        axis.set_ylabel(name, rotation=0, ha="right", va="center")
        axis.grid(True, alpha=0.3)
    axes[0].set_title(f"{panel.title}: residual ({panel.unit}) against pose; grey band: ±2σ assumed")
    axes[-1].set_xlabel("pose (data row)")
    _integer_ticks(axes[-1])
    return _png(figure)
