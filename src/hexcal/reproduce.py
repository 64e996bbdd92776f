"""The paper's Section 5 on a simulated Free-Hex: Tables 3-5, the multistart test and Fig. 8.

The paper validates its procedure on the real Free-Hex against the best available measurement of
its geometry (Table 1). Here Table 1 *is* the robot: readings are simulated along the paper's
241-pose sequence with Gaussian noise (by default 1 µm on the ball-bars, the accuracy the paper
states for them, and 1 µm on the encoders), and every calibration starts from the paper's Table 2
estimate. Three studies:

* **Tables 3-5**: the paper's three free sets — ``base`` (18 parameters), ``base,platform`` (36),
  ``base,platform,sensors,targets`` (54) — with each method, with the paper's metrics
  (:func:`correction_metrics`), iterations and seconds.
* **Multistart** (the paper's second calibration from 100 initial conditions): starts whose base and
  platform joints are displaced by up to 200 mm from the truth (:func:`hexcal.simulation.perturb`),
  plus one start with two joints at one point (where the paper's forward kinematics fails); a start
  counts as converged when the calibration ends with every joint within ``truth_tolerance`` of the
  truth.
* **Poses vs error** (Fig. 8): random subsets of ``n`` of the 241 poses, 36 parameters; mean and
  maximum joint error against the truth.
* **Layouts** (the reconfigurable use the paper is about, :func:`layouts_study`): the Free-Hex in
  three layouts (Table 1, then its feet put down :data:`LAYOUT_MOVE` mm elsewhere, twice), each
  calibrated alone (36 parameters) and all three together (the platform shared, the feet per layout:
  72 parameters); platform and feet errors against the truth beside their predicted σ.

Each calibration is one task (:func:`run_task`): a pure function of a picklable :class:`Task` whose
randomness comes from a seed spawned from ``Settings.seed`` and the task's index, so the numbers do
not depend on the executor (:mod:`hexcal.executor`) that runs them.
"""

from __future__ import annotations

import contextlib
import csv
import logging
import math
import threading
import time
from concurrent.futures import Executor
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from .calibration import CalibrationResult, calibrate
from .errors import UsageError
from .examples import example_geometry
from .executor import InlineExecutor, run_tasks, task_seeds
from .geometry import LIMBS, Geometry, parse_groups
from .measurements import Measurements
from .model.frames import align_free_frames
from .progress import stage
from .simulation import paper_sequence, perturb, simulate

__all__ = [
    "PAPER_SETS",
    "QUICK",
    "Reproduction",
    "Settings",
    "Task",
    "coincident_start",
    "correction_metrics",
    "joint_errors",
    "layout_robots",
    "layouts_study",
    "paper_published",
    "point_errors",
    "reproduce",
    "run_task",
]

logger = logging.getLogger("hexcal")

#: The free sets of the paper's Tables 3, 4 and 5.
PAPER_SETS = (("base",), ("base", "platform"), ("base", "platform", "sensors", "targets"))

#: What the paper reports in Section 5's text for Tables 3-5 (real Free-Hex data, MATLAB).
PAPER_REPORTED = {
    18: {"table": 3, "iterations": 15, "seconds": 23.0, "mean_correction_mm": 0.70,
         "mean_relative_percent": 0.42, "max_relative_percent": 0.50},
    36: {"table": 4, "iterations": 47, "seconds": 29.0, "mean_correction_mm": 1.94,
         "mean_relative_percent": 1.03, "max_relative_percent": 1.63},
    54: {"table": 5, "iterations": 75, "seconds": 35.0, "mean_correction_mm": 1.92,
         "mean_relative_percent": 1.04, "max_relative_percent": 2.81},
}

#: The point sets of each parameter group: (geometry attribute, point name prefix in the paper's tables).
POINT_GROUPS = {"base": ("base_joints", "F"), "platform": ("platform_joints", "M"),
                "sensors": ("sensor_platform_points", "S"), "targets": ("sensor_base_points", "T")}

#: The multistart study's free set (the paper's second calibration).
MULTISTART_SET = ("base", "platform")

#: A start is counted as "at the truth" when every joint ends within this many of the largest
#: standard deviation predicted for the Table-2-start ml calibration, unless a tolerance is given.
TRUTH_SIGMAS = 5.0

_PAPER_TABLES = "paper_results_tables3-5.csv"


@dataclass(frozen=True)
class Settings:
    """What to simulate and how many starts and subsets to run.

    Attributes
    ----------
    noise_encoder, noise_sensor : float
        Standard deviation of the simulated encoder and ball-bar noise, mm (default 1 µm each).
    seed : int
        Seeds the noise, the multistart displacements and the pose subsets.
    methods : tuple of str
        Calibration methods to compare (``"ml"``, ``"paper"``).
    starts : int
        Random multistart starts (one more, with two coincident joints, is added).
    displacement : float
        Largest displacement of a multistart joint from the truth, mm.
    pose_counts : tuple of int
        Subset sizes of the poses study (241, the whole sequence, is run once).
    subsets : int
        Random subsets per size.
    truth_tolerance : float, optional
        Largest joint error (mm) for a multistart run to count as converged to the truth; default
        ``TRUTH_SIGMAS`` times the largest predicted σ of the Table-2-start ml calibration.
    max_iterations : int, optional
        Iteration limit of every calibration (default: the library's per method, and
        ``multistart_iterations`` for the multistart).
    multistart_iterations : int
        Iteration limit of a multistart calibration when ``max_iterations`` is not given: the paper saw
        at most 90 iterations to convergence from its 100 starts; a start that needs more is counted as
        failed (and does not cost minutes).
    quick : bool
        Marks the reduced study (:data:`QUICK`).
    """

    noise_encoder: float = 0.001
    noise_sensor: float = 0.001
    seed: int = 0
    methods: tuple[str, ...] = ("ml", "paper")
    starts: int = 100
    displacement: float = 200.0
    pose_counts: tuple[int, ...] = (30, 45, 60, 90, 120, 150, 180, 210, 241)
    subsets: int = 10
    truth_tolerance: float | None = None
    max_iterations: int | None = None
    multistart_iterations: int = 100
    quick: bool = False


#: The reduced study used by ``--quick`` and the tests.
QUICK = Settings(starts=8, pose_counts=(45, 90, 241), subsets=3, quick=True)


# --------------------------------------------------------------------------------------------------
# Metrics


def point_errors(geometry: Geometry, reference: Geometry, groups) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Distance of each point of ``groups`` from its reference position, and the reference's norm.

    Only point groups count (``base`` joints F, ``platform`` joints M, ``sensors`` points S, ``targets``
    T); scalar groups such as offsets are left out.

    Parameters
    ----------
    geometry, reference : Geometry
        In the same frames (align free frames first, :func:`hexcal.model.frames.align_rigid`).
    groups : str or sequence of str

    Returns
    -------
    errors : numpy.ndarray, shape (k,)
        ``|p - p_ref|`` per point, mm.
    norms : numpy.ndarray, shape (k,)
        ``|p_ref|`` (the reference position vector's norm, in its own frame), mm.
    names : list of str
        ``F1 .. F6, M1 .., S1 .., T1 ..`` as in the paper's tables.

    Examples
    --------
    >>> g = example_geometry()
    >>> errors, norms, names = point_errors(g.replace(base_joints=g.base_joints + [0, 3, 4]), g, "base")
    >>> np.round(errors, 9).tolist(), names[0]
    ([5.0, 5.0, 5.0, 5.0, 5.0, 5.0], 'F1')
    """
    scale = reference.millimetres_per_unit
    errors, norms, names = [], [], []
    for group in parse_groups(groups):
        if group not in POINT_GROUPS:
            continue
        attribute, prefix = POINT_GROUPS[group]
        points, truth = getattr(geometry, attribute), getattr(reference, attribute)
        errors.append(np.linalg.norm(points - truth, axis=1) * scale)
        norms.append(np.linalg.norm(truth, axis=1) * scale)
        names += [f"{prefix}{k + 1}" for k in range(len(truth))]
    if not names:
        return np.zeros(0), np.zeros(0), []
    return np.concatenate(errors), np.concatenate(norms), names


def correction_metrics(geometry: Geometry, reference: Geometry, groups) -> dict[str, float]:
    """The paper's Section 5 figures of a calibrated geometry against a reference.

    With ``e_k = |p_k - p_k,ref|`` the distance of calibrated point ``k`` (every point of the free
    ``groups``, see :func:`point_errors`) from its reference position and ``r_k = |p_k,ref|`` the norm
    of the reference position vector (base frame for F and T, platform frame for M and S):

    * ``mean_correction_mm`` = mean of ``e_k`` (the paper's "average correction"),
    * ``mean_relative_percent`` = mean of ``100 e_k / r_k``,
    * ``max_relative_percent`` = max of ``100 e_k / r_k``.

    This reading of "the mean of the norm of the position vector error of each calibrated point"
    reproduces the paper's own figures from its Tables 3-5 and Table 1 (0.70 mm, 0.42 %, 0.50 % for
    Table 3; 1.94 mm, 1.03 %, 1.63 % for Table 4; 1.92 mm, 1.04 %, 2.81 % for Table 5; see
    :func:`paper_published`). Reference points at the origin are left out of the relative figures.

    Examples
    --------
    >>> g = example_geometry()
    >>> m = correction_metrics(g.replace(base_joints=g.base_joints + [1.0, 0, 0]), g, "base")
    >>> round(m["mean_correction_mm"], 12)
    1.0
    """
    errors, norms, _ = point_errors(geometry, reference, groups)
    relative = 100.0 * errors[norms > 0] / norms[norms > 0]
    if errors.size == 0:
        return {"mean_correction_mm": math.nan, "mean_relative_percent": math.nan, "max_relative_percent": math.nan}
    return {"mean_correction_mm": float(np.mean(errors)),
            "mean_relative_percent": float(np.mean(relative)) if relative.size else math.nan,
            "max_relative_percent": float(np.max(relative)) if relative.size else math.nan}


def joint_errors(geometry: Geometry, truth: Geometry) -> np.ndarray:
    """``|F_i - F_i,true|`` then ``|m_i - m_i,true|``, mm, shape (12,)."""
    return point_errors(geometry, truth, MULTISTART_SET)[0]


def _comparable(result: CalibrationResult, truth: Geometry) -> tuple[Geometry, bool]:
    """The calibrated geometry in the truth's frames: rigidly aligned where the free set leaves a frame free."""
    return align_free_frames(result.geometry, truth, result.free_groups)


def _read_paper_tables() -> dict[int, dict[str, np.ndarray]]:
    """``{table: {point name: (3,) mm}}`` from the packaged copy of the paper's Tables 3-5."""
    with resources.as_file(resources.files("hexcal") / "data" / _PAPER_TABLES) as path:
        text = Path(path).read_text(encoding="utf-8")
    rows = csv.DictReader(line for line in text.splitlines() if not line.startswith("#"))
    tables: dict[int, dict[str, np.ndarray]] = {}
    for row in rows:
        tables.setdefault(int(row["table"]), {})[row["point"]] = np.array([row["x"], row["y"], row["z"]], float)
    return tables


def paper_published() -> list[dict]:
    """The paper's Tables 3-5: what its text reports, and the same metrics recomputed from its tables.

    Returns
    -------
    list of dict
        Per table: ``parameters``, ``free``, the reported ``iterations``, ``seconds``,
        ``mean_correction_mm``, ``mean_relative_percent``, ``max_relative_percent``, and ``recomputed``:
        :func:`correction_metrics` of the table's geometry against Table 1.

    Examples
    --------
    >>> [round(p["recomputed"]["mean_correction_mm"], 2) for p in paper_published()]
    [0.7, 1.94, 1.92]
    """
    reference = example_geometry("reference")
    tables = _read_paper_tables()
    published = []
    for free in PAPER_SETS:
        parameters = int(reference.layout.indices(free).size)
        reported = PAPER_REPORTED[parameters]
        points = tables[reported["table"]]
        changes = {attribute: np.array([points[f"{prefix}{k + 1}"] for k in range(len(getattr(reference, attribute)))])
                   for attribute, prefix in POINT_GROUPS.values()}
        geometry = reference.replace(**changes)
        published.append({"parameters": parameters, "free": list(free), **reported,
                          "recomputed": correction_metrics(geometry, reference, free)})
    return published


# --------------------------------------------------------------------------------------------------
# Tasks


@dataclass(frozen=True)
class Context:
    """What every task shares: the true robot, the Table 2 start and the simulated readings."""

    truth: Geometry
    start: Geometry
    data: Measurements


@dataclass(frozen=True)
class Task:
    """One calibration of a study.

    Attributes
    ----------
    study : {"tables", "multistart", "poses"}
    index : int
        Start or subset number within the study (the calibration set for ``tables``).
    method : str
    free : tuple of str
    seed : numpy.random.SeedSequence, optional
        Draws the multistart displacement or the pose subset; None for the Table 2 start on all poses,
        or for the multistart's start with two coincident joints.
    poses : int, optional
        Subset size (``poses`` study).
    displacement : float
        Largest joint displacement of a multistart start from the truth, mm.
    max_iterations : int, optional
    keep : bool
        Return the whole :class:`~hexcal.calibration.CalibrationResult` (for the report).
    """

    study: str
    index: int
    method: str
    free: tuple[str, ...]
    seed: np.random.SeedSequence | None = None
    poses: int | None = None
    displacement: float = 0.0
    max_iterations: int | None = None
    keep: bool = False


def coincident_start(start: Geometry) -> Geometry:
    """``start`` with limb 2's base joint moved onto limb 1's: the paper's failure case."""
    base = start.base_joints.copy()
    base[1] = base[0]
    return start.replace(base_joints=base)


def _task_inputs(task: Task, context: Context) -> tuple[Geometry, Measurements]:
    if task.study == "multistart":
        if task.seed is None:
            return coincident_start(context.start), context.data
        millimetres = context.truth.millimetres_per_unit
        return perturb(context.truth, task.free, task.displacement / millimetres,
                       np.random.default_rng(task.seed)), context.data
    if task.study == "poses" and task.poses < context.data.count:
        rows = np.sort(np.random.default_rng(task.seed).choice(context.data.count, task.poses, replace=False))
        return context.start, context.data.subset(rows)
    return context.start, context.data


class _Collector(logging.Handler):
    """Appends each record to the list of the thread that is collecting (see :func:`_collected_warnings`)."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.local = threading.local()

    def emit(self, record: logging.LogRecord) -> None:
        messages = getattr(self.local, "messages", None)
        if messages is not None:
            messages.append(record.getMessage())


_COLLECTOR = _Collector()
_COLLECTING = {"tasks": 0, "saved": ([], True)}
_COLLECTING_LOCK = threading.Lock()


@contextlib.contextmanager
def _collected_warnings():
    """Collect the ``hexcal`` logger's warnings instead of printing them (a study has hundreds of starts).

    Thread-safe (a Dask worker runs several tasks at once in threads): the logger's handlers are
    replaced by the collector while any task runs, and each thread collects its own messages.
    """
    with _COLLECTING_LOCK:
        if _COLLECTING["tasks"] == 0:
            _COLLECTING["saved"] = (logger.handlers[:], logger.propagate)
            logger.handlers[:], logger.propagate = [_COLLECTOR], False
        _COLLECTING["tasks"] += 1
    messages: list[str] = []
    _COLLECTOR.local.messages = messages
    try:
        yield messages
    finally:
        _COLLECTOR.local.messages = None
        with _COLLECTING_LOCK:
            _COLLECTING["tasks"] -= 1
            if _COLLECTING["tasks"] == 0:
                handlers, propagate = _COLLECTING["saved"]
                logger.handlers[:], logger.propagate = handlers, propagate


def run_task(item: tuple[Task, Context]) -> dict:
    """Run one calibration of a study and measure it against the truth.

    Parameters
    ----------
    item : (Task, Context)

    Returns
    -------
    dict
        ``study``, ``index``, ``method``, ``parameters``, ``poses``, ``status``, ``converged``,
        ``iterations``, ``seconds``, the :func:`correction_metrics` of the free points, ``mean_error_mm``
        and ``max_error_mm`` over the 12 joints, ``start_error_mm`` (the start's largest joint
        displacement), ``aligned`` (whether frames were aligned before comparing), ``warnings`` and,
        with ``task.keep``, ``result``.
    """
    task, context = item
    start, data = _task_inputs(task, context)
    with _collected_warnings() as messages:
        result = calibrate(start, data, free=task.free, method=task.method, max_iterations=task.max_iterations)
    calibrated, aligned = _comparable(result, context.truth)
    errors = joint_errors(calibrated, context.truth)
    finite = bool(np.all(np.isfinite(errors)))
    record = {
        "study": task.study, "index": task.index, "method": task.method,
        "parameters": len(result.parameter_names), "free": list(result.free), "poses": data.count,
        "status": result.status, "converged": result.converged, "iterations": result.iterations,
        "seconds": result.seconds,
        **correction_metrics(calibrated, context.truth, task.free),
        "mean_error_mm": float(np.mean(errors)) if finite else math.nan,
        "max_error_mm": float(np.max(errors)) if finite else math.nan,
        "start_error_mm": float(np.max(joint_errors(start, context.truth))),
        "max_std_mm": float(np.max(result.std, initial=0.0) * context.truth.millimetres_per_unit),
        "aligned": aligned, "warnings": len(messages),
    }
    if task.keep:
        record["result"] = result
    return record


# --------------------------------------------------------------------------------------------------
# The studies


@dataclass(frozen=True)
class Reproduction:
    """Everything :func:`reproduce` found.

    Attributes
    ----------
    settings : Settings
    truth, start : Geometry
        Table 1 (the simulated robot) and Table 2 (the start of every calibration but the multistart's).
    data : Measurements
        The simulated readings (241 poses).
    calibrations : list of dict
        :func:`run_task` records of Tables 3-5 (with ``result``), per free set then method.
    multistart : list of dict
        Records of the multistart study, each with ``at_truth``.
    poses : list of dict
        Records of the poses study.
    truth_tolerance : float
        The multistart's joint-error threshold, mm.
    seconds : float
        Wall time of all studies.
    executor : str
        What ran them.
    """

    settings: Settings
    truth: Geometry
    start: Geometry
    data: Measurements
    calibrations: list[dict]
    multistart: list[dict]
    poses: list[dict]
    truth_tolerance: float
    seconds: float
    executor: str = ""
    paper: list[dict] = field(default_factory=paper_published)
    layouts: list[dict] = field(default_factory=list)

    def summary(self) -> dict:
        """The ``summary.json`` object (:func:`hexcal.report.reproduction.write_results` writes it)."""
        settings = asdict(self.settings)
        multistart = {method: _multistart_summary(self.multistart, method, self.truth_tolerance, self.settings)
                      for method in self.settings.methods}
        poses = {method: _poses_summary(self.poses, method) for method in self.settings.methods}
        first = "ml" if "ml" in self.settings.methods else self.settings.methods[0]
        return {
            "settings": {**settings, "units": "mm", "sequence_poses": self.data.count,
                         "truth": "Free-Hex, paper Table 1", "start": "paper Table 2"},
            "calibrations": [_calibration_summary(r) for r in self.calibrations],
            "paper": self.paper,
            "multistart": multistart[first],
            "multistart_by_method": multistart,
            "poses_study": poses[first],
            "poses_study_by_method": poses,
            "layouts_study": self.layouts,
            "seconds": self.seconds,
            "executor": self.executor,
        }


def _calibration_summary(record: dict) -> dict:
    keys = ("parameters", "free", "method", "converged", "status", "iterations", "seconds", "mean_correction_mm",
            "mean_relative_percent", "max_relative_percent", "mean_error_mm", "max_error_mm", "max_std_mm")
    summary = {key: record[key] for key in keys}
    summary["compared"] = "after align_rigid (frames free)" if record["aligned"] else "directly"
    summary["history"] = [float(c) for c in record["result"].history]
    return summary


def _multistart_summary(records: list[dict], method: str, tolerance: float, settings: Settings) -> dict:
    mine = [r for r in records if r["method"] == method]
    at_truth = [r for r in mine if r["at_truth"]]
    coincident = [r for r in mine if r["index"] == settings.starts]
    return {"method": method, "starts": len(mine), "converged": len(at_truth),
            "solver_converged": sum(r["converged"] for r in mine),
            "coincident_joints_converged": bool(coincident and coincident[0]["at_truth"]),
            "tolerance_mm": tolerance, "displacement_mm": settings.displacement,
            "max_iterations": max((r["iterations"] for r in at_truth), default=0),
            "median_seconds": float(np.median([r["seconds"] for r in mine])) if mine else math.nan}


def _poses_summary(records: list[dict], method: str) -> list[dict]:
    rows = []
    for count in sorted({r["poses"] for r in records if r["method"] == method}):
        group = [r for r in records if r["method"] == method and r["poses"] == count]
        means = np.array([r["mean_error_mm"] for r in group])
        maxima = np.array([r["max_error_mm"] for r in group])
        finite = np.isfinite(means)
        rows.append({"poses": count, "subsets": len(group), "converged": sum(r["converged"] for r in group),
                     "mean_error_mm": float(np.mean(means[finite])) if finite.any() else math.nan,
                     "max_error_mm": float(np.mean(maxima[finite])) if finite.any() else math.nan,
                     "worst_max_error_mm": float(np.max(maxima[finite])) if finite.any() else math.nan,
                     "iterations": [r["iterations"] for r in group]})
    return rows


def _check_settings(settings: Settings, sequence_poses: int) -> None:
    if settings.seed < 0:
        raise UsageError(f"seed: expected an integer >= 0, got {settings.seed}")
    if not settings.methods or any(m not in ("ml", "paper") for m in settings.methods):
        raise UsageError(f"methods: expected some of ml, paper, got {settings.methods}")
    if min(settings.starts, settings.subsets, settings.multistart_iterations) < 1:
        raise UsageError(f"starts, subsets and multistart iterations: expected >= 1, got {settings.starts}, "
                         f"{settings.subsets} and {settings.multistart_iterations}")
    bad = [n for n in settings.pose_counts if not 7 <= n <= sequence_poses]
    if bad or not settings.pose_counts:
        raise UsageError(f"pose counts: expected values in 7..{sequence_poses}, got {list(settings.pose_counts)}")


def _simulated_context(settings: Settings, seed: np.random.SeedSequence) -> Context:
    truth, start = example_geometry("reference"), example_geometry("start")
    data = simulate(truth, paper_sequence(truth), noise_encoder=settings.noise_encoder,
                    noise_sensor=settings.noise_sensor, rng=np.random.default_rng(seed))
    return Context(truth=truth, start=start, data=data)


def _study_tasks(settings: Settings, context: Context, seeds) -> tuple[list[Task], list[Task], list[Task]]:
    """The tasks of the three studies; seeds: (multistart parent, poses parent)."""
    limit = settings.max_iterations
    tables = [Task("tables", k, method, free, max_iterations=limit, keep=True)
              for k, free in enumerate(PAPER_SETS) for method in settings.methods]
    start_seeds = [*task_seeds(seeds[0], settings.starts), None]  # None: the coincident-joints start
    multistart = [Task("multistart", k, method, MULTISTART_SET, seed=s, displacement=settings.displacement,
                       max_iterations=limit or settings.multistart_iterations)
                  for k, s in enumerate(start_seeds) for method in settings.methods]
    counts = sorted(set(settings.pose_counts))
    subset_seeds = task_seeds(seeds[1], len(counts) * settings.subsets)
    poses = [Task("poses", j * settings.subsets + k, method, MULTISTART_SET,
                  seed=subset_seeds[j * settings.subsets + k], poses=n, max_iterations=limit)
             for j, n in enumerate(counts) for k in range(1 if n == context.data.count else settings.subsets)
             for method in settings.methods]
    return tables, multistart, poses


#: Rough CPU seconds of one calibration by study and method (Free-Hex, 241 poses), for the order in which
#: :func:`reproduce` hands them out: a far start by the paper's method takes ~1 s (up to ~15 s), by ml
#: ~0.5 s; a Table 2 start ~0.2 s, less on fewer poses.
_COSTS = {("multistart", "paper"): 1.0, ("multistart", "ml"): 0.5, ("tables", "paper"): 0.4,
          ("tables", "ml"): 0.2, ("poses", "paper"): 0.4, ("poses", "ml"): 0.2}


def _expected_cost(task: Task) -> float:
    """What :data:`_COSTS` expects ``task`` to take, scaled by its share of the paper's 241 poses."""
    return _COSTS.get((task.study, task.method), 1.0) * (1.0 if task.poses is None else task.poses / 241)


def _without_result(record: dict) -> dict:
    return {key: value for key, value in record.items() if key != "result"}


def _truth_tolerance(settings: Settings, calibrations: list[dict]) -> float:
    if settings.truth_tolerance is not None:
        return float(settings.truth_tolerance)
    reference = [r for r in calibrations if r["free"] == list(MULTISTART_SET) and r["method"] == "ml"]
    record = reference[0] if reference else next(r for r in calibrations if r["free"] == list(MULTISTART_SET))
    return TRUTH_SIGMAS * record["max_std_mm"]


def reproduce(settings: Settings = Settings(), executor: Executor | None = None, describe: str = "",
              progress: bool = True) -> Reproduction:
    """Run the paper's Section 5 studies on a simulated Free-Hex.

    Parameters
    ----------
    settings : Settings
        Noise, seed, methods, study sizes (:data:`QUICK` for a short run).
    executor : concurrent.futures.Executor, optional
        Where the calibrations run (:func:`hexcal.executor.make_executor`); default in this process.
    describe : str
        What the executor is, for the summary.
    progress : bool
        Report the stages and the calibrations done (:mod:`hexcal.progress`).

    Returns
    -------
    Reproduction
    """
    began = time.perf_counter()
    _check_settings(settings, len(paper_sequence(example_geometry("reference"))))
    noise_seed, multistart_seed, poses_seed, layouts_seed = task_seeds(settings.seed, 4)
    if progress:
        stage("reproduce: simulating the Free-Hex readings")
    context = _simulated_context(settings, noise_seed)
    tables, multistart, poses = _study_tasks(settings, context, (multistart_seed, poses_seed))
    executor = executor or InlineExecutor()
    if progress:
        stage(f"reproduce: {len(multistart) + len(tables) + len(poses)} calibrations on "
              f"{describe or type(executor).__name__}")
    # the poses study's whole sequence is Table 4's calibration (same start, data, free set and limit)
    table_4 = {t.method: k for k, t in enumerate(tables) if t.free == MULTISTART_SET}
    repeated = [t.poses == context.data.count and t.method in table_4 for t in poses]
    tasks = multistart + tables + [t for t, again in zip(poses, repeated, strict=True) if not again]
    # one batch keeps every worker busy to the end, the longest tasks first; split by study afterwards
    order = sorted(range(len(tasks)), key=lambda k: _expected_cost(tasks[k]), reverse=True)
    done = run_tasks(run_task, [(tasks[k], context) for k in order], executor, "reproduce" if progress else None)
    everything = [None] * len(tasks)
    for k, record in zip(order, done, strict=True):
        everything[k] = record
    multistart_records = everything[:len(multistart)]
    calibrations = everything[len(multistart):len(multistart) + len(tables)]
    ran = iter(everything[len(multistart) + len(tables):])
    poses_records = [{**_without_result(calibrations[table_4[t.method]]), "study": "poses", "index": t.index}
                     if again else next(ran) for t, again in zip(poses, repeated, strict=True)]
    tolerance = _truth_tolerance(settings, calibrations)
    for record in multistart_records:
        record["at_truth"] = bool(record["max_error_mm"] <= tolerance)
    if progress:
        stage("reproduce: the layouts study")
    layouts = layouts_study(settings, layouts_seed)
    return Reproduction(settings=settings, truth=context.truth, start=context.start, data=context.data,
                        calibrations=calibrations, multistart=multistart_records, poses=poses_records,
                        truth_tolerance=tolerance, seconds=time.perf_counter() - began,
                        executor=describe or type(executor).__name__, layouts=layouts)


#: How far (mm) each foot of the Free-Hex is put down from where it was, for each new layout.
LAYOUT_MOVE = 25.0
#: Number of layouts of the layouts study.
LAYOUT_COUNT = 3


def layout_robots(rng: np.random.Generator) -> tuple[list[Geometry], list[Geometry]]:
    """The layouts study's robots: the truth and the start of each layout (see :func:`layouts_study`).

    Returns
    -------
    truths, starts : list of Geometry
        :data:`LAYOUT_COUNT` of each: Table 1, then its feet moved by ``rng``; Table 2 with the same moves.
    """
    from .simulation import move_feet

    truth, table2 = example_geometry("reference"), example_geometry("start")
    truths = [truth, *(move_feet(truth, LAYOUT_MOVE, rng) for _ in range(LAYOUT_COUNT - 1))]
    starts = [table2.replace(base_joints=table2.base_joints + t.base_joints - truth.base_joints) for t in truths]
    return truths, starts


def layouts_study(settings: Settings, seed) -> list[dict]:
    """The layouts study: three layouts of the Free-Hex, each calibrated alone and all together.

    The truth of layout 1 is Table 1; layouts 2 and 3 have every foot moved :data:`LAYOUT_MOVE` mm in
    the base plane (:func:`hexcal.simulation.move_feet`). Each layout's start is Table 2 with its feet
    moved by the same amounts (the move is known; Table 2's error is not). Readings along the paper's
    sequence with the settings' noise; the stated σ are the simulated ones. Free: base and platform,
    alone (36 parameters each) and together with the base per layout (72).

    Returns
    -------
    list of dict
        One row per layout and fit (``"alone"``, ``"together"``): ``layout``, ``fit``, ``parameters``,
        ``converged``, ``iterations``, ``seconds``, ``platform_error_mm`` / ``feet_error_mm`` (largest
        joint error against the truth) and ``platform_std_mm`` / ``feet_std_mm`` (largest predicted
        joint std, ``sqrt`` of the trace of its position covariance).
    """
    from .analysis import joint_std

    rng = np.random.default_rng(seed)
    truths, starts = layout_robots(rng)
    data = [simulate(t, paper_sequence(t), noise_encoder=settings.noise_encoder, noise_sensor=settings.noise_sensor,
                     rng=rng) for t in truths]
    options = dict(free=MULTISTART_SET, sigma_encoder=settings.noise_encoder, sigma_sensor=settings.noise_sensor,
                   max_iterations=settings.max_iterations)

    def rows(fit: str, result, layouts: list[int], geometries) -> list[dict]:
        std = joint_std(result.parameter_names, result.covariance, MULTISTART_SET)
        platform = max(v for k, v in std.items() if ".platform" in k)
        common = {"fit": fit, "parameters": len(result.parameter_names), "converged": result.converged,
                  "iterations": result.iterations, "seconds": result.seconds, "platform_std_mm": platform}
        found = []
        for position, (k, geometry) in enumerate(zip(layouts, geometries, strict=True)):
            suffix = "" if position == 0 else f"~{position + 1}"
            feet = max(v for name, v in std.items() if name.endswith(f".base{suffix}"))
            errors = joint_errors(geometry, truths[k])  # feet, then platform joints
            found.append({"layout": k + 1, **common, "platform_error_mm": float(errors[LIMBS:].max()),
                          "feet_error_mm": float(errors[:LIMBS].max()), "feet_std_mm": feet})
        return found

    study = []
    for k in range(LAYOUT_COUNT):
        result = calibrate(starts[k], data[k], **options)
        study += rows("alone", result, [k], [result.geometry])
    together = calibrate(starts, data, per_session=("base",), **options)
    study += rows("together", together, list(range(LAYOUT_COUNT)), together.session_geometries)
    return study
