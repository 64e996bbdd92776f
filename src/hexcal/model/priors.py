"""Priors from the drawing: each parameter's design value ± its manufacturing tolerance.

A tolerance ``t_i`` on a free parameter ``p_i`` adds one weighted equation to the fit,

    (p_i - p0_i) / t_i = 0 ± 1,

where ``p0_i`` is the start estimate's value (the design value). In the errors-in-variables normal
equations with the poses eliminated (:mod:`hexcal.model.schur`) that adds ``Λ = diag(1 / t²)`` to
the information ``H`` and ``Λ (p - p0)`` to the gradient ``b``; the cost gains half the sum of the
squared equations. The estimate is then the maximum a posteriori one with Gaussian priors, and the
covariance ``C = (H + Λ)^{-1}`` the posterior one.

How much each prior, not the data, decided a parameter is read off the identity
``C H + C Λ = I``: the diagonal of ``C H`` is the share of the data (the "resolution" of the parameter,
as in geophysical inversion), the diagonal of ``C Λ`` the share of the prior,

    prior share_i = (C Λ)_ii = C_ii / t_i²,    data share_i = (C H)_ii = 1 - prior share_i,

the posterior variance over the prior variance, between 0 (the data alone fix the parameter; the
prior changes nothing) and 1 (the data see nothing of it: its value and std are the drawing's). The
rank (``identifiable``) and the directions the data cannot see (``unidentifiable``) are computed
without the priors: they say what the data see.

Tolerances come from the geometry file's ``[tolerance]`` table (:attr:`hexcal.geometry.Geometry.tolerances`)
or from the caller (``prior=`` in Python, ``--prior`` on the command line), per group or per
parameter: a parameter's own entry wins over its group's; the caller's entry wins over the file's
for the same key.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..geometry import Geometry, ParameterLayout, pack, tolerance_values
from .schur import ReducedSystem
from .sessions import original_name

__all__ = ["Prior", "add_prior", "parameter_tolerances", "prior_for", "prior_summary"]


def parameter_tolerances(geometry: Geometry, prior: Mapping | None = None) -> np.ndarray:
    """The tolerance of every parameter of ``geometry``'s layout, NaN where none (length units, radians).

    Parameters
    ----------
    geometry : Geometry
        Its ``tolerances`` (from the geometry file) apply first.
    prior : mapping, optional
        ``{group or parameter name: tolerance}``: a number, or ``(length, angle)`` for a group with
        angles (radians); overrides the geometry's entry of the same key.

    Returns
    -------
    numpy.ndarray, shape (len(geometry.layout),)

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> g = example_geometry()
    >>> t = parameter_tolerances(g, {"base": 0.5, "limb1.base.z": 0.1})
    >>> t[:4].tolist(), int(np.isnan(t).sum()) == len(t) - 18
    ([0.5, 0.5, 0.1, 0.5], True)
    """
    entries = dict(geometry.tolerances)
    entries.update(tolerance_values(geometry, dict(prior or {}), "prior"))
    layout = geometry.layout
    tolerances = np.full(len(layout), np.nan)
    angular = layout.angular
    # groups first, then single names: a parameter's own entry wins over its group's
    for key in sorted(entries, key=lambda k: k in layout.names):
        values = entries[key]
        index = layout.indices([key])
        lengths, angles = (values[0], values[-1])
        tolerances[index] = np.where(angular[index], angles, lengths)
    return tolerances


@dataclass(frozen=True, eq=False)
class Prior:
    """The prior equations ``(p - center) / tolerance`` of the free parameters.

    Attributes
    ----------
    center : numpy.ndarray, shape (c,)
        The start estimate's values of the free parameters (parameter units, radians).
    tolerance : numpy.ndarray, shape (c,)
        Per free parameter, NaN where it has no prior.
    """

    center: np.ndarray
    tolerance: np.ndarray

    @property
    def precision(self) -> np.ndarray:
        """``1 / tolerance²`` per free parameter (0 without a prior), shape (c,)."""
        return np.where(np.isnan(self.tolerance), 0.0, 1.0 / np.where(np.isnan(self.tolerance), 1.0,
                                                                        self.tolerance) ** 2)

    @property
    def count(self) -> int:
        """Number of prior equations."""
        return int(np.sum(~np.isnan(self.tolerance)))

    def residuals(self, values: np.ndarray) -> np.ndarray:
        """The weighted prior equations at the free parameter ``values`` (c,): ``(p - center) / t`` (0 without)."""
        return np.sqrt(self.precision) * (np.asarray(values, dtype=float) - self.center)

    def cost(self, values: np.ndarray) -> float:
        """Half the sum of the squared prior equations at ``values``."""
        return 0.5 * float(np.sum(self.residuals(values) ** 2))

    def predicted_decrease(self, values: np.ndarray, step: np.ndarray) -> float:
        """The decrease of :meth:`cost` from ``values`` by ``step`` (exact: the equations are linear)."""
        return self.cost(values) - self.cost(np.asarray(values) + step)

    def shares(self, covariance: np.ndarray) -> np.ndarray:
        """Per free parameter, the share of its posterior information due to the prior, ``C_ii / t_i²``.

        ``covariance`` (c, c) is the posterior one (data and priors). 0 without a prior.
        """
        return np.clip(np.diag(covariance) * self.precision, 0.0, 1.0)


def prior_for(start: Geometry, free_indices: np.ndarray, prior: Mapping | None = None,
              work: Geometry | None = None) -> Prior | None:
    """The :class:`Prior` of the free parameters, or None when none of them has a tolerance.

    Parameters
    ----------
    start : Geometry
        The start estimate: its tolerances apply; its values are the centres (without ``work``).
    free_indices : numpy.ndarray of int
        Full-layout positions of the free parameters, in ``work``'s layout (else ``start``'s).
    prior : mapping, optional
        As for :func:`parameter_tolerances`.
    work : Geometry, optional
        The working geometry of several sessions (:mod:`hexcal.model.sessions`): a later session's
        copy of a parameter takes its original's tolerance, about that session's own start value.
    """
    tolerances = parameter_tolerances(start, prior)
    if work is None:
        positions = np.asarray(free_indices, dtype=int)
        center = pack(start)[positions]
    else:
        positions = np.array([start.layout.index(original_name(work.layout.names[k])) for k in free_indices],
                             dtype=int)
        center = pack(work)[free_indices]
    selected = tolerances[positions]
    if np.all(np.isnan(selected)):
        return None
    return Prior(center=center, tolerance=selected)


def add_prior(reduced: ReducedSystem, prior: Prior | None, values: np.ndarray) -> ReducedSystem:
    """The reduced normal equations with the prior equations at free parameter ``values`` added.

    ``H + Λ`` and ``b + Λ (p - center)``; unchanged when ``prior`` is None.
    """
    if prior is None:
        return reduced
    precision = prior.precision
    return dataclasses.replace(reduced, information=reduced.information + np.diag(precision),
                               gradient=reduced.gradient + precision * (np.asarray(values) - prior.center))


def prior_summary(layout: ParameterLayout, names, prior: Prior | None,
                  posterior: np.ndarray) -> dict[str, dict[str, float]]:
    """Per free parameter with a prior: ``{"tolerance", "std", "share"}`` (file units; degrees for angles).

    ``share`` is the prior's share of the parameter's posterior information (see
    :meth:`Prior.shares`): near 1 when the drawing, not the data, decided it.
    """
    if prior is None:
        return {}
    std = layout.file_values(names, np.sqrt(np.clip(np.diag(posterior), 0.0, None)))
    tolerance = layout.file_values(names, np.nan_to_num(prior.tolerance))
    shares = prior.shares(posterior)
    return {name: {"tolerance": tolerance[name], "std": std[name], "share": float(share)}
            for name, share, t in zip(names, shares, prior.tolerance, strict=True) if not np.isnan(t)}
