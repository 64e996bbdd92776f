"""The calibration problem, built once, and the fit each solver returns.

:func:`hexcal.calibration.calibrate` checks its arguments, takes the free set, the working layout and
the frame fix from :class:`~hexcal.model.setup.ProblemSetup` (as :func:`hexcal.analysis.analyze` does),
works out the noise model, and bundles them in a frozen :class:`CalibrationProblem`: the start geometry, the stacked
readings and their sessions, the free set, the sigmas, the frame fix, the prior, the loss and the
budget. Both solvers (:func:`~hexcal.calibration.ml.solve_ml`,
:func:`~hexcal.calibration.paper.solve_paper`) take it and return a :class:`Fit`; the result
(:func:`~hexcal.calibration.result.finish`) is built from the two. What depends only on the problem
(the Jacobian column map, the step lengths, the row weights) is worked out once, on first use.

A fit's :class:`Status` is a string enum: its members compare equal to, and serialise as, the
strings of the summary JSON (``"converged"``, ``"iteration-limit"``, ...).
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from ..geometry import Geometry, unpack
from ..measurements import Measurements
from ..model.evaluation import Evaluation, column_map, evaluate, length_equivalents
from ..model.frames import FrameFix
from ..model.priors import Prior
from ..model.schur import ReducedSystem
from ..model.uncertainty import Spectrum

__all__ = ["CalibrationProblem", "Fit", "Status"]

#: The default step tolerance, millimetres (the paper's).
DEFAULT_TOLERANCE_MM = 1e-6


class Status(enum.StrEnum):
    """Why a fit stopped (the summary's ``status``)."""

    CONVERGED = "converged"
    """The step or the cost's fall met the tolerance, no step can lower the cost beyond rounding, or the next
    step would move the parameters by less than 1.4e-3 of their standard deviation."""
    ITERATION_LIMIT = "iteration-limit"
    """The budget ran out first."""
    STALLED = "stalled"
    """No step lowers the cost, or it stagnates far above the noise."""
    FK_FAILED = "fk-failed"
    """The paper method: forward kinematics fails for every pose, or for many more after a step."""
    DIVERGED = "diverged"
    """The paper method: the cost becomes non-finite."""
    MISFIT = "misfit"
    """Converged, but the residuals are far above what the noise allows
    (:func:`~hexcal.calibration.variance.misfit`)."""


@dataclass(frozen=True, eq=False)
class CalibrationProblem:
    """Everything a calibration's solvers and its result share.

    Attributes
    ----------
    start : Geometry
        The user's start estimate (a :class:`~hexcal.model.sessions.SessionGeometry` with the
        per-session copies for several layouts): the fixed parameters keep its values, the prior is
        centred on it and the ``"start"`` frame convention refers to it.
    data : Measurements
        Every data row, the sessions stacked (n rows).
    free_indices : numpy.ndarray of int, shape (c,)
        Full-layout indices (of ``start``'s layout) of the free parameters.
    sigmas : numpy.ndarray, shape (m,)
        Standard deviation of each residual row, length units (radians for tracker orientations).
    session : numpy.ndarray of int, shape (n,)
        0-based session of each row (default: all 0).
    method : {"ml", "paper"}
    free, fixed : tuple of str
        The free and the fixed groups and single parameters as asked for (canonical order).
    fix : FrameFix, optional
        How the frames the data cannot see are fixed (None: not needed, e.g. a solver called alone).
    prior : Prior, optional
        Prior equations of the free parameters.
    loss : {"linear", "huber", "soft_l1", "cauchy"}
    f_scale : float
        Robust loss scale, sigma units.
    tolerance : float
        Step tolerance, length units (angles as arc length at the robot's size); default 1e-6 mm.
    max_iterations : int
        The budget of the whole calibration, counted over all restarts.
    progress : callable, optional
        ``progress(iteration, cost)`` after each iteration, ``iteration`` counted over all the
        calibration's starts and re-fits (as its budget is).
    """

    start: Geometry
    data: Measurements
    free_indices: np.ndarray
    sigmas: np.ndarray
    session: np.ndarray | None = None
    method: str = "ml"
    free: tuple[str, ...] = ()
    fixed: tuple[str, ...] = ()
    fix: FrameFix | None = None
    prior: Prior | None = None
    loss: str = "linear"
    f_scale: float = 2.0
    tolerance: float | None = None
    max_iterations: int = 200
    progress: Callable[[int, float], None] | None = None

    def __post_init__(self):
        if self.session is None:
            object.__setattr__(self, "session", np.zeros(self.data.count, dtype=int))
        if self.tolerance is None:
            object.__setattr__(self, "tolerance", DEFAULT_TOLERANCE_MM / self.start.millimetres_per_unit)

    def with_sigmas(self, sigmas: np.ndarray) -> CalibrationProblem:
        """The same problem with other row sigmas (m,)."""
        return dataclasses.replace(self, sigmas=sigmas)

    @cached_property
    def columns(self) -> np.ndarray:
        """For each full-layout parameter its Jacobian column, -1 when fixed (:func:`column_map`)."""
        return column_map(self.start, self.free_indices)

    @cached_property
    def lengths(self) -> np.ndarray:
        """Per free parameter, the length one unit of it moves a reading by, shape (c,)."""
        return length_equivalents(self.start, self.free_indices, self.data)

    @cached_property
    def base_weights(self) -> np.ndarray:
        """``1 / sigma`` of every row and equation, shape (n, m) (missing readings not yet zeroed)."""
        return np.ones((self.data.count, len(self.sigmas))) / self.sigmas

    @cached_property
    def names(self) -> tuple[str, ...]:
        """Names of the free parameters, shape (c,)."""
        return self.start.layout.names_of(self.free_indices)

    def geometry(self, parameters: np.ndarray) -> Geometry:
        """The geometry of a full-layout parameter vector (unchecked: trial values may be non-finite)."""
        return unpack(self.start, parameters, checked=False)

    def evaluate(self, parameters: np.ndarray, poses: np.ndarray, jacobians: bool = True) -> Evaluation:
        """Residuals (and Jacobians, free columns) of every row at ``parameters`` and ``poses`` (n, 6)."""
        return evaluate(self.geometry(parameters), poses, self.data, self.columns if jacobians else None,
                        jacobians=jacobians, session=self.session)


@dataclass
class Fit:
    """Where a solver stands, and what it returns: the same shape from every method.

    Attributes
    ----------
    parameters : numpy.ndarray
        Full-layout parameter vector.
    poses : numpy.ndarray, shape (n, 6)
    weights : numpy.ndarray, shape (n, m), optional
        The final row weights: ``1 / sigma`` (times the robust-loss weight) where a reading exists,
        0 where it is missing.
    history : list of float
        The cost at the start and after each iteration.
    iterations : int
    earlier_iterations : int
        Iterations the calibration spent on other starts before this fit's own, so that progress
        counts over the whole calibration (its budget is counted so).
    status : Status
    message : str
    evaluation : Evaluation, optional
        At ``parameters`` and ``poses``, every free column: unweighted, so it stands whatever the
        sigmas (reused by a refit, the noise estimate and the result); None when not at hand.
    analysis : (Evaluation, Spectrum), optional
        The evaluation and information spectrum at the final parameters and poses, when the solver
        stopped where it stood (the result reuses them); None otherwise.
    reduction : ReducedSystem, optional
        The solver's weighted, pose-reduced system behind ``analysis`` (its evaluation, ``weights``):
        its pose factors serve the noise estimate; only with ``analysis``.
    confirmed : bool
        Another start converged to the same minimum (a misfit, if any, is not the start's).
    extra : dict
        Method-specific summary keys.
    """

    parameters: np.ndarray
    poses: np.ndarray
    weights: np.ndarray | None = None
    history: list[float] = field(default_factory=list)
    iterations: int = 0
    earlier_iterations: int = 0
    status: Status = Status.ITERATION_LIMIT
    message: str = ""
    evaluation: Evaluation | None = None
    analysis: tuple[Evaluation, Spectrum] | None = None
    reduction: ReducedSystem | None = None
    confirmed: bool = False
    extra: dict = field(default_factory=dict)

    @property
    def converged(self) -> bool:
        return self.status == Status.CONVERGED
