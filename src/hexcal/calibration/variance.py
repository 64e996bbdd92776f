"""Unknown noise: each instrument's sigma estimated from the data (variance components).

The readings fall into instrument groups: the encoders (limb rows ``l1 .. l6``), the distance
sensors, and per tracker its position rows and (pose tracker) its orientation rows. A group whose
sigma neither the command line nor the geometry file states is *estimated* (``auto``).

Variance-component estimation (Helmert, Förstner)
-------------------------------------------------
At a least-squares solution with row weights ``w_i = 1 / sigma_i`` the weighted residuals
``e_i = w_i v_i`` of a group ``g`` have, when the weights are right, ``E[sum_g e_i^2] = r_g`` with the
group's *redundancy* ``r_g = n_g - sum_{i in g} h_ii``: its readings less its share of the hat
matrix ``J (J^T J)^+ J^T`` (``J`` the weighted Jacobian of all unknowns, poses and parameters). So

    sigma_g^2  <-  sigma_g^2 * (sum_{i in g} e_i^2) / r_g

and the fit is repeated with the new weights until the sigmas settle. With the poses eliminated
(:mod:`hexcal.model.schur`) the hat matrix splits into orthogonal parts: the pose part
``Y_k Y_k^T`` (``Y_k`` the whitened pose Jacobian of pose ``k``, orthonormal columns) and the
parameter part ``P~ H^+ P~^T`` with ``P~_k = (I - Y_k Y_k^T) P_k``, whose ``P~^T P~`` is the reduced
information ``H``. A group's share of the leverage is therefore

    sum_{i in g} |Y_k,i|^2  +  trace(H^+ G_g),    G_g = sum_k P~_k^T S_g P~_k

(``S_g`` selects the group's rows), formed like ``H`` itself, linear in the poses. The shares of all
groups add up to the unknowns the data determine (6 per pose plus the rank), so the redundancies
add up to the degrees of freedom of ``chi2_per_dof``. The std of an estimate is
``sigma_g / sqrt(2 r_g)`` (a chi-square variable with ``r_g`` degrees of freedom).

Floors. Noise-free (simulated) data leave residuals at rounding: an estimate is never below
:data:`ROUNDING_FLOOR` times the robot's size (radians for orientations), so no weight is infinite and
nothing divides by zero. A group whose redundancy is below :data:`MINIMUM_REDUNDANCY` cannot be
estimated: it keeps its start value (the replicate scatter, else the 1 µm default) and the message says
so.

Methods. In the ml fit the components are those of its own errors-in-variables problem. The paper's
method treats the encoders as exact, so its residuals cannot tell the encoders' noise from the
sensors': its solution is judged in the errors-in-variables model (poses refined at its geometry), and
the paper's fit is re-run with the sigmas found.

Replicates (pure error)
-----------------------
Poses commanded twice with the same encoder readings (the paper's sequence runs twice) read the same
true pose: the scatter of every reading within such a set is the instrument's noise, whatever the
model (:func:`replicate_sigmas`). It is the start value of an estimated group and, beside a stated
sigma, the reference against which a misfit is judged (:func:`misfit`). Such sets are rows in one cell
of a fine grid over the encoder readings (:func:`replicate_sets`) that repeat as tightly as a commanded
pose does, or as the other sets do: among thousands of random poses two distinct ones share a cell by
chance, and their distance would pass for the noise.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import UsageError
from ..geometry import LIMBS, Geometry
from ..measurements import Measurements
from ..medians import median
from ..model.evaluation import (
    DEFAULT_ORIENTATION_SIGMA,
    DEFAULT_SIGMA_MM,
    POSE_BLOCK,
    Evaluation,
    ParameterJacobian,
    RowLayout,
)
from ..model.schur import ReducedSystem, reduce_poses
from ..model.uncertainty import Spectrum, covariance, covariance_factor, spectrum

logger = logging.getLogger("hexcal")

__all__ = [
    "AUTO",
    "MINIMUM_REDUNDANCY",
    "ROUNDING_FLOOR",
    "HatPieces",
    "NoiseEstimate",
    "NoiseGroup",
    "NoiseModel",
    "above_replicates",
    "hat_pieces",
    "missing_zeros",
    "noise_model",
    "replicate_sets",
    "replicate_sigmas",
    "variance_components",
    "zero_notes",
]

#: The value that asks for a sigma estimated from the data.
AUTO = "auto"
#: No estimated sigma is below this times the robot's size (lengths) or this many radians.
ROUNDING_FLOOR = 1e-9
#: A group needs at least this redundancy (readings less their share of the unknowns) to be estimated.
MINIMUM_REDUNDANCY = 2.0
#: The estimates have settled when no sigma changes by more than this fraction in one round, or by
#: more than :data:`SETTLED_STD` of its own standard deviation.
SETTLED = 1e-3
#: A sigma whose change in one round is below this share of its estimate's std has settled: the rest
#: of the way is noise. An instrument with little redundancy (the encoders beside a 0.5 mm tracker:
#: 5 of 648 readings' worth, std above the estimate) otherwise drifts 10 % a round for 20 rounds.
SETTLED_STD = 0.1
#: At most this many re-fits with updated sigmas.
MAX_ROUNDS = 20
#: Rows whose encoder readings all agree to this fraction of the readings' range are replicates.
REPLICATE_TOLERANCE = 1e-2
#: A replicate set's spread (rms deviation of its encoder readings from their means, per degree of
#: freedom) at most this fraction of a grid cell: two distinct poses that share a cell by chance lie
#: anywhere in it (spread 0.28 of a cell at the median), and as tight as this with probability 0.5 %
#: (two points uniform in a 6-D cube). A pose commanded again repeats to its noise, far below a cell.
REPLICATE_SPREAD = 0.1
#: Where at least :data:`REPLICATE_CONSENSUS` sets have a median spread below :data:`REPLICATE_TYPICAL`, a
#: set up to :data:`REPLICATE_FACTOR` times that median is a replicate set too: the sets' spreads are then the
#: instruments' repeatability, which the grid finds even where it is a good share of a cell (the commanded
#: readings of a sequence lie on multiples of its step: 30 µm encoders on the paper's 20 mm sequence
#: spread 0.15 of a cell). Gaussian noise leaves a pair of rows more than 2.3 times the median spread
#: with probability 1e-4; backlash (repeats approached from different directions) widens some sets several
#: times over the others (9 times on the real-like rig's 0.2 mm backlash).
REPLICATE_FACTOR = 5.0
#: The sets needed for a median spread (:data:`REPLICATE_FACTOR`).
REPLICATE_CONSENSUS = 3
#: A median spread (in cells) below which the sets show a repeatability, not chance: a chance pair is
#: this tight with probability 14 %, the median of 3 chance sets with probability 5 %, of 5 with 2 %.
REPLICATE_TYPICAL = 0.2


@dataclass(frozen=True)
class NoiseGroup:
    """The readings of one instrument that share a sigma.

    Attributes
    ----------
    name : str
        ``"encoder"``, ``"sensor"``, ``"<tracker>.position"`` or ``"<tracker>.orientation"``.
    instrument : str
        ``"encoder"``, ``"sensor"`` or the tracker's name (per-session copies share their instrument).
    rows : numpy.ndarray of int
        Rows of the pose block (:class:`~hexcal.model.evaluation.RowLayout`) in the group.
    estimated : bool
        The sigma is estimated from the data (nothing stated, or ``auto``).
    source : str
        Where the sigma comes from: ``"estimated"``, ``"command line"``, ``"geometry file"``.
    angular : bool
        Orientation rows (radians).
    stated_part : bool
        The stated rows of an instrument whose other rows are estimated (some sensors state a sigma,
        the others none): the instrument's per-instrument value is its estimated group's.
    """

    name: str
    instrument: str
    rows: np.ndarray
    estimated: bool
    source: str
    angular: bool = False
    stated_part: bool = False


@dataclass(frozen=True)
class NoiseModel:
    """The sigma of every residual row and how each group's is found.

    Attributes
    ----------
    sigmas : numpy.ndarray, shape (m,)
        Start value per row: the stated sigma, else (estimated groups) the replicate scatter when
        there are replicates, else the 1 µm / 0.01 degree default. Length units, radians.
    groups : tuple of NoiseGroup
    floor : float
        :data:`ROUNDING_FLOOR` times the robot's size (length units).
    replicates : dict of str to float
        The replicate (pure-error) sigma per group name where replicates exist.
    replicate_freedom : dict of str to int
        Its degrees of freedom.
    sets : numpy.ndarray of int, shape (n,), optional
        The replicate set of each pose of the data (:func:`replicate_sets`), -1 for none.
    """

    sigmas: np.ndarray
    groups: tuple[NoiseGroup, ...]
    floor: float
    replicates: dict = field(default_factory=dict)
    replicate_freedom: dict = field(default_factory=dict)
    sets: np.ndarray | None = None

    @property
    def estimated(self) -> tuple[NoiseGroup, ...]:
        """The groups whose sigma is estimated from the data."""
        return tuple(g for g in self.groups if g.estimated)

    def group_floor(self, group: NoiseGroup) -> float:
        """The lowest sigma an estimate of ``group`` may take."""
        return ROUNDING_FLOOR if group.angular else self.floor

    def group_sigma(self, group: NoiseGroup, sigmas: np.ndarray | None = None) -> float:
        """One sigma for ``group``: the rms of its rows' ``sigmas`` (default the model's), shape (m,)."""
        return float(np.sqrt(np.mean((self.sigmas if sigmas is None else sigmas)[group.rows] ** 2)))


@dataclass(frozen=True)
class NoiseEstimate:
    """The variance components at one solution.

    Attributes
    ----------
    sigmas : dict of str to float
        Per group name, the sigma the data give (``sqrt(sum v^2 / r_g)``; for a group whose rows carry
        different stated sigmas, their rms times the group's variance factor). Length units, radians.
    std : dict of str to float
        Std of each estimate, ``sigma / sqrt(2 r_g)``.
    redundancy : dict of str to float
        ``r_g`` per group.
    readings : dict of str to int
        Readings per group.
    squares : dict of str to float
        ``e^T S_g e``, the weighted squared residuals per group.
    helmert : (numpy.ndarray, numpy.ndarray), optional
        The Helmert matrix and redundancies the estimate was solved from (:func:`helmert_matrix`): every
        weight scaled by one factor leaves them as they are (the hat matrix does not change).
    """

    sigmas: dict
    std: dict
    redundancy: dict
    readings: dict
    squares: dict = field(default_factory=dict)
    helmert: tuple | None = field(default=None, repr=False, compare=False)


def _stated(value, what: str):
    """None, :data:`AUTO` or a positive number; anything else is a usage error naming ``what``."""
    if value is None or (isinstance(value, str) and value == AUTO):
        return value
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise UsageError(f"{what}: expected a positive number or 'auto', got {value!r}") from None
    if not (np.isfinite(number) and number > 0):
        raise UsageError(f"{what}: expected a positive number or 'auto', got {value!r}")
    return number


def _tracker_sigmas(sigma_tracker) -> tuple:
    """``(position, orientation)``, each None, :data:`AUTO` or a number, from the argument."""
    if sigma_tracker is None:
        return None, None
    if isinstance(sigma_tracker, str):
        value = _stated(sigma_tracker, "sigma of the trackers")
        return value, value
    values = tuple(sigma_tracker)
    if len(values) not in (1, 2):
        raise UsageError(f"sigma of the trackers: expected (position[, orientation]), got {sigma_tracker!r}")
    position = _stated(values[0], "sigma of the tracker positions")
    orientation = _stated(values[1], "sigma of the tracker orientations") if len(values) > 1 else None
    return position, orientation


def _choose(argument, stated, what_stated: str):
    """``(sigma or None, source)``: the command line first, then the file, else estimated."""
    if isinstance(argument, float):
        return argument, "command line"
    if argument is None and stated is not None:
        return stated, what_stated
    return None, "estimated"


def noise_model(geometry: Geometry, data: Measurements, sigma_encoder=None, sigma_sensor=None,
                sigma_tracker=None, geometry_source: str = "geometry file") -> NoiseModel:
    """Which sigma every residual row starts from, and which groups are estimated.

    Parameters
    ----------
    geometry : Geometry
        Its stated sigmas (``[encoder] sigma``, sensor and tracker ``sigma``) apply where the
        arguments are None.
    data : Measurements
        The readings (for the replicate scatter).
    sigma_encoder, sigma_sensor : float or "auto", optional
        Length units. None: the geometry's, else estimated; ``"auto"``: estimated even when the
        geometry states one.
    sigma_tracker : (float or "auto", float or "auto") or "auto", optional
        Position (length units) and orientation (radians) of every tracker.

    Returns
    -------
    NoiseModel

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> from hexcal.simulation import paper_sequence, simulate
    >>> g = example_geometry()
    >>> model = noise_model(g, simulate(g, paper_sequence(g)), sigma_sensor=0.002)
    >>> [(group.name, group.source) for group in model.groups]
    [('encoder', 'estimated'), ('sensor', 'command line')]
    """
    encoder_argument = _stated(sigma_encoder, "sigma of the encoders")
    sensor_argument = _stated(sigma_sensor, "sigma of the distance sensors")
    position_argument, orientation_argument = _tracker_sigmas(sigma_tracker)
    layout = RowLayout.of(geometry)
    default = DEFAULT_SIGMA_MM / geometry.millimetres_per_unit
    sigmas = np.full(len(layout), default)
    groups = []

    def add(name, instrument, rows, value, source, angular=False, stated_part=False):
        rows = np.asarray(rows, dtype=int)
        if value is not None:
            sigmas[rows] = value
        elif angular:
            sigmas[rows] = DEFAULT_ORIENTATION_SIGMA
        groups.append(NoiseGroup(name, instrument, rows, value is None, source, angular, stated_part))

    add("encoder", "encoder", np.arange(LIMBS), *_choose(encoder_argument, geometry.encoder_sigma, geometry_source))
    if geometry.sensor_count:
        sensor_rows = LIMBS + np.arange(geometry.sensor_count)
        stated = geometry.sensor_sigmas
        if isinstance(sensor_argument, float) or (sensor_argument is None and not np.isnan(stated).any()):
            value, source = _choose(sensor_argument, 1.0, geometry_source)
            add("sensor", "sensor", sensor_rows, value, source)
            if sensor_argument is None:
                sigmas[sensor_rows] = stated
        elif sensor_argument is None and not np.isnan(stated).all():
            # some sensors stated, the others estimated: two groups of one instrument kind
            known = ~np.isnan(stated)
            add("sensor", "sensor", sensor_rows[~known], None, "estimated")
            add("sensor (stated)", "sensor", sensor_rows[known], 1.0, geometry_source, stated_part=True)
            sigmas[sensor_rows[known]] = stated[known]
        else:
            add("sensor", "sensor", sensor_rows, None, "estimated")
    instruments = {}
    for tracker in geometry.trackers:
        instrument = tracker.name
        rows = [k for k, name in enumerate(layout.names) if name.split(".")[0] == tracker.name]
        instruments.setdefault(instrument, {"tracker": tracker, "position": [], "orientation": []})
        instruments[instrument]["position"] += [k for k in rows if layout.kinds[k] == "tracker-position"]
        instruments[instrument]["orientation"] += [k for k in rows if layout.kinds[k] == "tracker-orientation"]
    for instrument, parts in instruments.items():
        stated = parts["tracker"].sigma or ()
        add(f"{instrument}.position", instrument, parts["position"],
            *_choose(position_argument, stated[0] if stated else None, geometry_source))
        if parts["orientation"]:
            add(f"{instrument}.orientation", instrument, parts["orientation"],
                *_choose(orientation_argument, stated[1] if len(stated) > 1 else None, geometry_source),
                angular=True)
    if sigma_tracker is not None and not instruments:
        logger.warning("a tracker sigma was given, but the geometry has no tracker: it is ignored")
    if sigma_sensor is not None and not geometry.sensor_count:
        logger.warning("a sensor sigma was given, but the geometry has no distance sensor: it is ignored")
    model = NoiseModel(sigmas=sigmas, groups=tuple(groups), floor=ROUNDING_FLOOR * geometry.size)
    sets = replicate_sets(data.encoders)
    replicates = replicate_sigmas(geometry, data, model, sets)
    for group in model.estimated:
        if replicates.get(group.name, (0.0, 0))[0] > model.group_floor(group):
            sigmas[group.rows] = replicates[group.name][0]
    return NoiseModel(sigmas=sigmas, groups=model.groups, floor=model.floor,
                      replicates={name: value[0] for name, value in replicates.items()},
                      replicate_freedom={name: value[1] for name, value in replicates.items()}, sets=sets)


def replicate_sets(encoders: np.ndarray) -> np.ndarray:
    """Which rows repeat another row's encoder readings: a set number per row (-1: no replicate).

    Two rows are candidates when their encoder readings fall in the same cell of a grid whose spacing
    is :data:`REPLICATE_TOLERANCE` of the largest range of one encoder over the data (the commanded
    readings are the same; the noise is far below a step of the sequence), a gross reading left out
    of that range (one beyond the encoder's 1st or 99th percentile by more than their distance). Each encoder's grid is
    shifted (by one of 16 fractions of a cell) so that the fewest readings lie near a cell boundary:
    the commanded readings of a sequence sit on multiples of its step, and a grid whose boundaries
    fall there would split their replicates (two grids half a cell apart still split a 6-D set cut
    by one grid in one encoder and by the other in another).

    A cell's rows are a replicate set when they repeat as a commanded pose does, not as neighbours
    that share a cell by chance (among thousands of random poses some pair does, 0.3 of a cell
    apart): the set's spread ``s`` (rms deviation of its readings from their means, per degree of
    freedom, in cells) is at most :data:`REPLICATE_SPREAD`, or at most :data:`REPLICATE_FACTOR`
    times the median spread of the sets where that median is below :data:`REPLICATE_TYPICAL` and
    there are :data:`REPLICATE_CONSENSUS` sets or more (the repeatability the other sets show). Linear
    in the rows (one sort of a key packing the six cells, else a lexsort), whatever the number of
    repetitions.

    Parameters
    ----------
    encoders : numpy.ndarray, shape (n, 6)
        Encoder readings, encoder units.

    Returns
    -------
    numpy.ndarray of int, shape (n,)
        Sets numbered 0, 1, ... in the lexicographic order of their cells.

    Examples
    --------
    >>> replicate_sets(np.array([[0.0] * 6, [5.0] * 6, [1e-4] * 6]))
    array([ 0, -1,  0])
    >>> replicate_sets(np.array([[0.0] * 6, [5.0] * 6, [1e-2] * 6]))  # apart by a cell's fifth
    array([-1, -1, -1])
    """
    encoders = np.asarray(encoders, dtype=float)
    sets = np.full(len(encoders), -1)
    if len(encoders) < 2:
        return sets
    # the range over the readings within one 1-99 percentile range of those percentiles: a gross
    # reading (one mistyped cell) would otherwise widen the cells past the sequence's step and make
    # replicates of different poses
    low, high = np.percentile(encoders, [1, 99], axis=0)
    inside = (encoders >= 2 * low - high) & (encoders <= 2 * high - low)
    lowest = np.where(inside, encoders, np.inf).min(axis=0)
    spread = float(np.max(np.where(inside, encoders, -np.inf).max(axis=0) - lowest))
    if spread == 0:
        return sets
    scaled = (encoders - lowest) / (REPLICATE_TOLERANCE * spread)
    shifts = np.arange(16) / 16.0
    sample = scaled[:: max(1, len(scaled) // 4096)]  # the shift is chosen on at most ~4096 rows
    shifted = sample[:, :, None] + shifts  # (rows, 6, 16)
    fractions = shifted - np.floor(shifted)  # shifted % 1.0 to the bit, at a sixth of numpy.remainder's cost
    near = np.sum((fractions < 0.1) | (fractions > 0.9), axis=0)  # readings near a boundary, (6, 16)
    cells = np.floor(scaled + shifts[np.argmin(near, axis=1)]).astype(np.int64)
    component = _cell_numbers(cells)
    shared = np.bincount(component) > 1
    repeated = np.flatnonzero(shared[component])
    if repeated.size == 0:
        return sets
    candidate = (np.cumsum(shared) - 1)[component[repeated]]  # the shared cells numbered in their order
    spreads = _set_spreads(scaled[repeated], candidate)
    limit = REPLICATE_SPREAD
    typical = float(median(spreads))
    if spreads.size >= REPLICATE_CONSENSUS and typical < REPLICATE_TYPICAL:
        limit = max(limit, REPLICATE_FACTOR * typical)
    kept = spreads <= limit
    member = kept[candidate]
    sets[repeated[member]] = np.cumsum(kept)[candidate[member]] - 1
    return sets


def _cell_numbers(cells: np.ndarray) -> np.ndarray:
    """Each row's cell numbered in the lexicographic order of the cells, (n,), from integer cells (n, 6).

    The six cell indices packed into one int64 key (first encoder most significant) where their ranges
    allow, so that one argsort does what a lexsort of the six columns does at several times its cost;
    numpy.unique(cells, axis=0) sorts rows as records, slower still.
    """
    offset = cells - cells.min(axis=0)
    sizes = offset.max(axis=0) + 1
    if float(np.prod(sizes.astype(float))) < 2.0**62:
        strides = np.r_[np.cumprod(sizes[:0:-1])[::-1], 1].astype(np.int64)
        key = offset @ strides
        order = np.argsort(key, kind="stable")
        ordered = key[order]
        new_cell = np.r_[True, ordered[1:] != ordered[:-1]]
    else:  # readings far apart (gross ones): the cells do not pack into 63 bits
        order = np.lexsort(cells.T[::-1])
        ordered = cells[order]
        new_cell = np.r_[True, np.any(ordered[1:] != ordered[:-1], axis=1)]
    numbers = np.empty(len(cells), dtype=np.int64)
    numbers[order] = np.cumsum(new_cell) - 1
    return numbers


def _set_spreads(values: np.ndarray, sets: np.ndarray) -> np.ndarray:
    """Per set, the rms deviation of its rows' ``values`` (m, k) from the set's means, per degree of freedom.

    ``sets`` (m,) numbers the sets 0, 1, ..., each with two rows or more; the degrees of freedom of a set
    of ``c`` rows are ``k (c - 1)``.
    """
    count = int(sets.max()) + 1
    rows = np.bincount(sets, minlength=count)
    squares = np.zeros(count)
    for column in values.T:
        means = np.bincount(sets, weights=column, minlength=count) / rows
        squares += np.bincount(sets, weights=(column - means[sets]) ** 2, minlength=count)
    return np.sqrt(squares / (values.shape[1] * (rows - 1)))


def _pooled_std(values: np.ndarray, sets: np.ndarray) -> tuple[float, int]:
    """Pooled within-set std of ``values`` (n, k) (NaN = missing) and its degrees of freedom."""
    member = sets >= 0
    values, sets = values[member], sets[member]
    present = np.isfinite(values)
    filled = np.where(present, values, 0.0)
    count = int(sets.max()) + 1 if sets.size else 0  # sets 0, 1, ...: one without members adds nothing
    total, freedom = 0.0, 0
    for column, known in zip(filled.T, present.T, strict=True):
        counts = np.bincount(sets, weights=known, minlength=count)
        sums = np.bincount(sets, weights=column, minlength=count)
        means = np.divide(sums, counts, out=np.zeros(count), where=counts > 0)
        total += float(np.sum(((column - means[sets]) * known) ** 2))
        freedom += int(np.sum(np.maximum(counts - 1, 0)))
    return (float(np.sqrt(total / freedom)) if freedom else 0.0), freedom


def replicate_sigmas(geometry: Geometry, data: Measurements, model: NoiseModel,
                     sets: np.ndarray | None = None) -> dict[str, tuple[float, int]]:
    """The pure-error sigma of every group from poses repeated with the same encoder readings.

    Encoders in length units (times their scale); tracker orientations as the rotation from each
    set's first reading, per axis, radians. A group whose readings are identical within every set
    (e.g. encoders that a servo brought to the same count) has no pure-error estimate and is left out.

    Returns
    -------
    dict of str to (float, int)
        Per group name, the sigma and its degrees of freedom; empty when no pose repeats.
    """
    sets = replicate_sets(data.encoders) if sets is None else sets
    if not np.any(sets >= 0):
        return {}
    columns = {"encoder": data.encoders * geometry.encoder_scale}
    layout = RowLayout.of(geometry)
    sensor_names = list(geometry.sensor_names)
    values = {}
    for group in model.groups:
        if group.instrument == "encoder":
            block = columns["encoder"]
        elif group.instrument == "sensor":
            block = data.sensors[:, [sensor_names.index(layout.names[k]) for k in group.rows]]
        else:
            block = _tracker_block(data, group, sets)
        sigma, freedom = _pooled_std(block, sets)
        if freedom and sigma > 0:
            values[group.name] = (sigma, freedom)
    return values


def _tracker_block(data: Measurements, group: NoiseGroup, sets: np.ndarray) -> np.ndarray:
    """A tracker's position readings, or its orientations as rotation vectors from each set's first."""
    from scipy.spatial.transform import Rotation  # here: scipy takes half a second to import

    readings = data.trackers[group.instrument]
    if not group.angular:
        return readings[:, :3]
    vectors = np.full((len(readings), 3), np.nan)
    for number in range(int(sets.max(initial=-1)) + 1):
        members = np.flatnonzero((sets == number) & np.isfinite(readings[:, 3]))
        if members.size > 1:
            rotations = Rotation.from_quat(readings[members, 3:])
            vectors[members] = (rotations[0].inv() * rotations).as_rotvec()
    return vectors


@dataclass(frozen=True, eq=False)
class HatPieces:
    """The weighted, pose-reduced pieces of the hat matrix at a fit (:func:`hat_pieces`).

    Helmert's matrix and the sensor-zero test of one fit and weights share them.

    Attributes
    ----------
    present : numpy.ndarray of bool, shape (n, m)
        Which readings exist and carry weight.
    projector : numpy.ndarray, shape (n, m, m)
        Per pose ``D_k (I - Y_k Y_k^T)``, the part of the residual space a pose cannot absorb (rows and
        columns of missing readings zero).
    parameters : ParameterJacobian
        The weighted parameter Jacobian.
    information : Spectrum
        Of ``H + diag(precision)``; its pseudo-inverse (:func:`covariance`) is the parameters' share, the
        prior equations' information (:mod:`hexcal.model.priors`) taking their share of the unknowns.
    """

    present: np.ndarray
    projector: np.ndarray
    parameters: ParameterJacobian
    information: Spectrum

    def scaled(self, factor: float) -> HatPieces:
        """The pieces with every row weight multiplied by ``factor``: the projectors stay, ``P`` and ``H`` scale."""
        return HatPieces(present=self.present, projector=self.projector,
                         parameters=replace(self.parameters, values=self.parameters.values * factor),
                         information=self.information.scaled(factor))


def hat_pieces(evaluation: Evaluation, weights: np.ndarray, precision: np.ndarray | None = None,
               information: Spectrum | None = None, reduced: ReducedSystem | None = None) -> HatPieces:
    """The :class:`HatPieces` of ``evaluation`` at row ``weights`` (n, m).

    ``precision`` (c,): the prior equations' weights (see :func:`helmert_matrix`). ``information``: the
    spectrum of ``H`` at these weights when the caller has it (the solver's), not formed again; likewise
    ``reduced``, the weighted pose reduction of ``evaluation`` (:func:`~hexcal.model.schur.reduce_poses`).
    """
    if reduced is None:
        pose_jacobian = evaluation.pose_jacobian * weights[..., None]
        reduced = reduce_poses(pose_jacobian, evaluation.parameters.scaled(weights),
                               information=information is None)
    parameters = reduced.parameter_jacobian
    if information is None:
        information = spectrum(reduced.information if precision is None else
                               reduced.information + np.diag(precision))
    whitened = reduced.whitened_pose_jacobian  # (n, m, 6)
    present = (weights != 0) & evaluation.valid
    projector = np.eye(whitened.shape[1]) - whitened @ np.swapaxes(whitened, 1, 2)
    projector *= present[:, :, None]
    return HatPieces(present=present, projector=projector, parameters=parameters, information=information)


def helmert_matrix(evaluation: Evaluation, weights: np.ndarray, groups, precision: np.ndarray | None = None,
                   cross_terms: bool = True, pieces: HatPieces | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Helmert's matrix ``T_gj = trace(S_g R S_j R)`` and the redundancies ``r_g = trace(S_g R)``.

    ``R = I - J (J^T J)^+ J^T`` is the residual projector of the weighted problem (poses and free
    parameters); ``S_g`` selects group ``g``'s readings. With the weighted residuals ``e``,
    ``E[e^T S_g e] = sum_j T_gj f_j`` where ``f_j`` is the ratio of group ``j``'s true variance to the
    one behind ``weights``; the rows of ``T`` add up to ``r``. With ``R = M - P~ H^+ P~^T`` (``M`` the
    per-pose projectors ``I - Y_k Y_k^T``, ``P~ = M P``) and ``H^+ = L L^T`` (:func:`covariance_factor`,
    ``L`` of shape (c, rank)), per pose ``Z_k = P~_k L`` (m, rank) and ``Q_k = Z_k Z_k^T``:

    ``T_gj = |S_g M S_j|^2 - 2 sum_k <S_g Q_k S_j, S_g M_k S_j> + <L^T G_g L, L^T G_j L>``,
    ``G_g = P~^T S_g P~`` (so ``L^T G_g L = sum_k Z_k^T S_g Z_k``), and ``r_g = trace(S_g M) - |S_g Z|^2``.

    ``Z`` is formed from the entries of ``P_k`` (each row's entries times their rows of ``L``: ``n E rank``
    work, not the ``n m c rank`` of the dense ``P_k``, each sum in that product's order) and one batched
    product with ``M_k``; each group's ``L^T G_g L`` one product of ``Z``'s rows: ``n E rank + n m rank^2``
    work in large BLAS calls, where the sums over parameter-Jacobian entries of every group pair took
    ``4 n m E^2``.

    Parameters
    ----------
    evaluation : Evaluation
        At the solution, with the parameter Jacobian of the free (fitted) columns.
    weights : numpy.ndarray, shape (n, m)
        Row weights of the fit (``1 / sigma``, 0 where a reading is missing).
    groups : sequence of NoiseGroup
    precision : numpy.ndarray, shape (c,), optional
        Prior equations' weights ``1 / tolerance^2`` of the free parameters (0: none).
    cross_terms : bool
        Form ``T``; False: only the redundancies (``T`` returned as zeros).
    pieces : HatPieces, optional
        :func:`hat_pieces` of ``evaluation``, ``weights`` and ``precision`` when the caller has them.

    Returns
    -------
    matrix : numpy.ndarray, shape (G, G)
    redundancies : numpy.ndarray, shape (G,)
        ``n_g`` less the group's share of the hat matrix's trace (computed apart from ``matrix``).
    """
    pieces = pieces or hat_pieces(evaluation, weights, precision)
    projector, parameters = pieces.projector, pieces.parameters
    factor = covariance_factor(pieces.information)  # L, (c, rank)
    count = len(projector)
    # a reading's share of the pose part of the hat matrix is 1 - M_ii (0 for a missing one)
    diagonal = np.diagonal(projector, axis1=1, axis2=2)
    redundancies = np.array([float(np.sum(diagonal[:, g.rows])) for g in groups])
    rank = factor.shape[1]
    reduced_grams = np.zeros((len(groups), rank, rank))  # L^T G_g L
    # per reading pair (i, j), summed over the poses: M_ij^2 and Q_ij M_ij; a group pair's terms are
    # then sums over its corner of these (m, m) matrices
    squares, crossed = np.zeros(projector.shape[1:]), np.zeros(projector.shape[1:])
    # each row's entries of P_k in the order of their columns, so that each sum runs in the order of the
    # product with the dense P_k (the same numbers, to the bit here): those columns and the entries' positions
    entry_rows = []
    for row in np.unique(parameters.rows):
        entries = np.flatnonzero(parameters.rows == row)
        entries = entries[np.argsort(parameters.columns[entries], kind="stable")]
        entry_rows.append((row, parameters.columns[entries], entries))
    for first in range(0, count, POSE_BLOCK):  # the (b, m, rank) blocks stay small
        block = slice(first, first + POSE_BLOCK)
        values = parameters.values[block]
        through = np.zeros((len(values), projector.shape[1], rank))  # P_k L, from the entries
        for row, columns, entries in entry_rows:
            through[:, row] = values[:, entries] @ factor[columns]
        through = projector[block] @ through  # Z_k, (b, m, rank)
        for a, group in enumerate(groups):
            rows = through[:, group.rows].reshape(-1, rank)
            if not cross_terms:  # |S_g Z|^2 alone: the squares of Z's rows, not their products
                redundancies[a] -= float(np.vdot(rows, rows))
                continue
            gram = rows.T @ rows
            redundancies[a] -= float(np.trace(gram))  # |S_g Z|^2
            reduced_grams[a] += gram
        if cross_terms:
            shares = through @ np.swapaxes(through, 1, 2)  # Q_k, (b, m, m)
            squares += np.sum(projector[block] ** 2, axis=0)
            crossed += np.sum(shares * projector[block], axis=0)
    matrix = np.zeros((len(groups), len(groups)))
    if cross_terms:
        for a, group in enumerate(groups):
            for b in range(a, len(groups)):  # T is symmetric
                corner = np.ix_(group.rows, groups[b].rows)  # S_g . S_j
                matrix[a, b] = float(np.sum(squares[corner])) - 2.0 * float(np.sum(crossed[corner]))
        flat = reduced_grams.reshape(len(groups), -1)
        matrix += flat @ flat.T
        matrix = np.triu(matrix) + np.triu(matrix, 1).T
    return matrix, redundancies


def _helmert_solve(system: np.ndarray, right: np.ndarray, fallback: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Variance factors from Helmert's equations, and ``2 diag(system^-1)`` (their variances).

    A factor the joint solution makes zero or negative (the data cannot tell that group's noise from
    another's at the current weights, or it is at rounding) takes the group's own estimate ``q_g / r_g``
    (``fallback``, Förstner's simplified step), which is never negative and moves towards the
    solution from any start.
    """
    factors = np.linalg.solve(system, right)
    factors = np.where(factors > 0, factors, fallback)
    return factors, 2.0 * np.diag(np.linalg.inv(system))


def variance_components(evaluation: Evaluation, weights: np.ndarray, model: NoiseModel,
                        sigmas: np.ndarray | None = None, use_replicates: bool = True,
                        precision: np.ndarray | None = None, pieces: HatPieces | None = None,
                        helmert: tuple[np.ndarray, np.ndarray] | None = None) -> NoiseEstimate:
    """The sigma of every group at a solution: one Fisher-scoring (Helmert) step of REML.

    The estimated groups' variance factors ``f`` solve ``(T_EE + D) f = q_E - T_ES 1 + D f_0``
    (:func:`helmert_matrix`; ``q_g = e^T S_g e``; the stated groups' factors held at 1), where the
    prior ``D f_0`` is the pure-error information of the replicates (``D = dof``, ``f_0`` their
    variance over the current one) or, without replicates, a ridge of 1e-3 of ``T``'s largest diagonal
    towards the current ratio: the fit alone may hardly tell two groups apart (on the paper's
    sequence the encoders' and the ball-bars' factors correlate at 0.96 and the ball-bars' alone has a
    std near 1), the replicates do. A stated group gets its a-posteriori sigma ``sigma sqrt(q_g / r_g)``.

    Parameters
    ----------
    evaluation : Evaluation
        At the solution (residuals, pose and free-parameter Jacobians).
    weights : numpy.ndarray, shape (n, m)
        The fit's row weights (``1 / sigma``, times a robust loss's weight; 0 where missing).
    model : NoiseModel
    sigmas : numpy.ndarray, shape (m,), optional
        The sigma behind ``weights`` per row (default ``model.sigmas``).
    use_replicates : bool
        Take the replicate scatter into the estimate.
    precision : numpy.ndarray, shape (c,), optional
        Prior equations' weights (see :func:`helmert_matrix`).
    pieces : HatPieces, optional
        :func:`hat_pieces` of ``evaluation``, ``weights`` and ``precision`` when the caller has them.
    helmert : (numpy.ndarray, numpy.ndarray), optional
        :func:`helmert_matrix` of them, or of ``weights`` times a common factor (``NoiseEstimate.helmert``
        of an estimate there), when the caller has it: not formed again.

    Returns
    -------
    NoiseEstimate
        ``sigmas``: the updated sigma per group (estimated groups unclamped).
    """
    sigmas = model.sigmas if sigmas is None else sigmas
    groups = model.groups
    matrix, redundancies = helmert if helmert is not None else helmert_matrix(
        evaluation, weights, groups, precision, cross_terms=any(g.estimated for g in groups), pieces=pieces)
    weighted = evaluation.residuals * weights
    squares = np.array([float(np.sum(weighted[:, g.rows] ** 2)) for g in groups])
    current = np.array([model.group_sigma(g, sigmas) for g in groups])
    factors = np.where(redundancies > 0, squares / np.where(redundancies > 0, redundancies, 1.0), np.nan)
    variance = np.where(redundancies > 0, 2.0 / np.where(redundancies > 0, redundancies, 1.0), np.nan)
    estimated = np.array([g.estimated and redundancies[k] >= MINIMUM_REDUNDANCY for k, g in enumerate(groups)])
    if estimated.any():
        chosen = np.flatnonzero(estimated)
        held = np.flatnonzero(~estimated)
        system = matrix[np.ix_(chosen, chosen)]
        right = squares[chosen] - matrix[np.ix_(chosen, held)].sum(axis=1)
        prior = np.full(len(chosen), 1e-3 * float(np.max(np.diag(system))))
        centre = np.ones(len(chosen))
        for position, k in enumerate(chosen):
            freedom = model.replicate_freedom.get(groups[k].name, 0) if use_replicates else 0
            if freedom and model.replicates[groups[k].name] > model.group_floor(groups[k]):
                prior[position] = freedom
                centre[position] = (model.replicates[groups[k].name] / current[k]) ** 2
        system = system + np.diag(prior)
        factors[chosen], variance[chosen] = _helmert_solve(system, right + prior * centre, factors[chosen])
    estimate, std, redundancy, readings = {}, {}, {}, {}
    for k, group in enumerate(groups):
        factor = max(float(factors[k]), 0.0) if np.isfinite(factors[k]) else float("nan")
        sigma = current[k] * np.sqrt(factor)
        estimate[group.name] = sigma
        # delta method: sigma = current sqrt(f), so std(sigma) = current std(f) / (2 sqrt(f))
        std[group.name] = (current[k] * np.sqrt(variance[k]) / (2.0 * np.sqrt(factor))
                           if factor > 0 else float("nan"))
        redundancy[group.name] = float(redundancies[k])
        readings[group.name] = int(np.sum(evaluation.valid[:, group.rows] & (weights[:, group.rows] != 0)))
    return NoiseEstimate(sigmas=estimate, std=std, redundancy=redundancy, readings=readings,
                         squares={g.name: float(squares[k]) for k, g in enumerate(groups)},
                         helmert=(matrix, redundancies))


@dataclass(frozen=True)
class SettledNoise:
    """Where the variance-component iteration ended.

    Attributes
    ----------
    sigmas : numpy.ndarray, shape (m,)
        The sigma used per row in the final fit.
    estimate : NoiseEstimate
        The components at the final fit (every group, stated ones too: a stated sigma's check).
    rounds : int
        Re-fits with updated sigmas.
    notes : tuple of str
        Fallbacks (too little redundancy) and an iteration that did not settle, in words.
    evaluation : Evaluation or None
        ``assess`` at the final fit and weights, when the last round computed it (None when the weights
        were rescaled after it).
    pieces : HatPieces or None
        :func:`hat_pieces` at ``evaluation`` and the final weights (for :func:`missing_zeros`), None
        with ``evaluation`` or when ``assess`` judged the fit with other weights.
    """

    sigmas: np.ndarray
    estimate: NoiseEstimate
    rounds: int
    notes: tuple[str, ...] = ()
    evaluation: Evaluation | None = None
    pieces: HatPieces | None = None


def _sigma_text(value: float, group: NoiseGroup, units: str) -> str:
    return f"{np.degrees(value):.3g} degrees" if group.angular else f"{value:.3g} {units}"


def _at_rounding(model: NoiseModel, estimate: NoiseEstimate, sigmas: np.ndarray) -> bool:
    """Whether the estimated groups' pooled residual sigma is within 100 times the rounding floor.

    Then (noise-free data) every estimated group takes the floor: telling rounding errors apart by
    instrument means nothing.
    """
    groups = [g for g in model.estimated if estimate.redundancy[g.name] >= MINIMUM_REDUNDANCY]
    if not groups:
        return False
    pooled = sum(estimate.squares[g.name] * sigmas[g.rows[0]] ** 2 / model.group_floor(g) ** 2 for g in groups)
    return pooled / sum(estimate.redundancy[g.name] for g in groups) <= 100.0**2


def settle(model: NoiseModel, state, weights: np.ndarray, refit, assess, units: str = "mm",
           max_rounds: int | None = None, scale_invariant: bool = True, precision: np.ndarray | None = None,
           budget: int | None = None):
    """Re-estimate the estimated groups' sigmas and re-fit until they settle.

    Parameters
    ----------
    model : NoiseModel
        The start sigmas (those of the fit ``state``) and the groups.
    state
        The fit with ``model.sigmas`` (a :class:`~hexcal.calibration.problem.Fit`).
    weights : numpy.ndarray, shape (n, m)
        Its row weights.
    refit : callable
        ``refit(sigmas, state) -> (state, weights)``: the fit continued with other sigmas.
    assess : callable
        ``assess(state, weights) -> (evaluation, weights)``: the evaluation at a fit (residuals, pose
        and free-parameter Jacobians) and the weights to judge it with.
    units : str
        For messages.
    max_rounds : int, optional
        Default :data:`MAX_ROUNDS`.
    scale_invariant : bool
        Scaling every sigma alike leaves the fit's solution as it is (least squares; not so with a
        robust loss, whose weights depend on the residuals in sigmas): then no re-fit is needed for it.
    precision : numpy.ndarray, shape (c,), optional
        The fit's prior equations' weights (see :func:`helmert_matrix`).
    budget : int, optional
        The calibration's iteration budget, counted over the fit and its re-fits (``state.iterations``
        is the count so far; ``refit`` gives a re-fit what is left). A re-fit that runs out of it
        leaves the fit before it, with the sigmas behind that one and a note (the iterations it spent
        are counted). Default: no budget.

    Returns
    -------
    state, weights, SettledNoise
        The final fit, its weights and the sigmas behind it.
    """
    max_rounds = MAX_ROUNDS if max_rounds is None else max_rounds
    sigmas = model.sigmas.copy()
    notes, kept = [], set()
    rounds, first_iterations = 0, state.iterations
    while True:
        evaluation, judged = assess(state, weights)
        pieces = hat_pieces(evaluation, judged, precision, *_solver_analysis(state, evaluation, judged is weights))
        estimate = variance_components(evaluation, judged, model, sigmas, precision=precision, pieces=pieces)
        updated = sigmas.copy()
        for group in model.estimated:
            freedom = estimate.redundancy[group.name]
            if not freedom >= MINIMUM_REDUNDANCY:
                if group.name not in kept:
                    kept.add(group.name)
                    where = ("its start value (the replicate scatter)" if group.name in model.replicates and rounds == 0
                             else "its start value (the 1 µm default)" if rounds == 0
                             else "where the estimation left it: the other instruments' readings take up its share")
                    notes.append(f"too little redundancy to estimate the {group.name} sigma ({freedom:.2g} of "
                                 f"{estimate.readings[group.name]} readings, {MINIMUM_REDUNDANCY:g} needed): kept at "
                                 f"{_sigma_text(sigmas[group.rows[0]], group, units)}, {where}; state it if known")
                continue
            updated[group.rows] = max(estimate.sigmas[group.name], model.group_floor(group))
        if _at_rounding(model, estimate, sigmas):
            for group in model.estimated:
                updated[group.rows] = model.group_floor(group)
        ratio = updated / sigmas
        common = float(median(ratio))
        # per row: the share a sigma may still change by and count as settled
        settled = np.full_like(ratio, SETTLED)
        for group in model.estimated:
            with np.errstate(invalid="ignore", divide="ignore"):
                share = SETTLED_STD * estimate.std[group.name] / sigmas[group.rows[0]]
            settled[group.rows] = max(SETTLED, share) if np.isfinite(share) else SETTLED
        if scale_invariant and float(np.max(np.abs(ratio / common - 1.0))) <= SETTLED:
            # every sigma scaled alike (to the settling tolerance): the fit's solution does not change,
            # only its weights; one common factor keeps the weights exactly those of the sigmas
            ratio = np.full_like(ratio, common)
            if common != 1.0:  # every sigma stated: the solver's weights and information stand as they are
                sigmas = sigmas * common
                # least squares: the weights are 1 / sigma where a reading exists, formed as the solver
                # forms them (a rescaled copy differs in rounding, which ill-conditioned directions amplify)
                same_weights = judged is weights
                weights = np.where(weights != 0, 1.0 / sigmas, 0.0)
                # the information scales by 1 / common^2: the solver's spectrum and the hat-matrix pieces
                # follow exactly, without forming them again
                if getattr(state, "analysis", None) is not None:
                    state.analysis = (state.analysis[0], state.analysis[1].scaled(1.0 / common))
                    state.reduction = None  # its weighted parameter Jacobian is for the old weights
                if same_weights:
                    pieces, judged = pieces.scaled(1.0 / common), weights
                else:
                    evaluation = None
            if float(np.max(np.abs(ratio - 1.0))) > SETTLED:
                # the estimate again at the scaled sigmas (its ridge and replicate prior are centred on them);
                # with the solver's weights scaled, the hat matrix and the Helmert matrix stand as they are
                helmert = estimate.helmert if evaluation is not None else None
                if evaluation is None:
                    evaluation, judged = assess(state, weights)
                    pieces = hat_pieces(evaluation, judged, precision,
                                        *_solver_analysis(state, evaluation, judged is weights))
                estimate = variance_components(evaluation, judged, model, sigmas, precision=precision,
                                               pieces=pieces, helmert=helmert)
            break
        if np.all(np.abs(ratio - 1.0) <= settled) or getattr(state, "status", "converged") != "converged":
            break
        # at most a factor 10 per round: the first estimates, at weights far from the truth, may be wild
        updated = sigmas * np.clip(ratio, 0.1, 10.0)
        change = float(np.max(np.abs(updated / sigmas - 1.0)))
        if rounds == max_rounds:
            notes.append(f"the estimated sigmas had not settled after {max_rounds} re-fits (last change "
                         f"{100 * change:.2g}%)")
            break
        if budget is not None and state.iterations >= budget:
            notes.append(_budget_note(budget, rounds, change))
            break
        refitted, refitted_weights = refit(updated, state)
        if budget is not None and refitted.status == "iteration-limit":
            # the re-fit ran out of what was left: the fit before it stands (its sigmas, evaluation and
            # estimate are those of the loop's last round), with the iterations the re-fit spent counted
            state.iterations = refitted.iterations
            rounds += 1
            notes.append(_budget_note(budget, rounds, change, during=True))
            break
        sigmas, state, weights = updated, refitted, refitted_weights
        rounds += 1
    if state.iterations != first_iterations and state.message:
        # the message counts the first fit's iterations; the result's count (summary, file header) all
        state.message += (f" (then {rounds} re-fit{'s' if rounds > 1 else ''} with the estimated sigmas: "
                          f"{state.iterations} iterations in all)")
    # the hat-matrix pieces stand for the final fit only where they were formed at its evaluation and weights
    final = evaluation is not None and judged is weights
    return state, weights, SettledNoise(sigmas=sigmas, estimate=estimate, rounds=rounds, notes=tuple(notes),
                                        evaluation=evaluation, pieces=pieces if final else None)


def _budget_note(budget: int, rounds: int, change: float, during: bool = False) -> str:
    """The note of a fit whose estimated sigmas could not settle within the iteration budget.

    ``rounds`` re-fits ran, the last one out of budget if ``during``; ``change`` is the sigmas' last relative change.
    """
    when = (f"in re-fit {rounds}" if during else f"after {rounds} re-fit{'s' if rounds != 1 else ''}" if rounds
            else "before its first re-fit")
    return (f"the estimated sigmas had not settled when the budget of {budget} iterations ran out {when} (last "
            f"change {100 * change:.2g}%): the fit is that at the sigmas before; raise max_iterations to settle them")


def _solver_analysis(state, evaluation: Evaluation, same_weights: bool) -> tuple[Spectrum | None, ReducedSystem | None]:
    """The spectrum and pose reduction the solver left with its fit (``state.analysis``, ``state.reduction``),
    when they are those of ``evaluation``; ``(None, None)`` otherwise.

    The solver keeps them where its last step found nothing to gain: its evaluation, weights and prior
    are the final fit's, so the reduction and its information are the ones :func:`hat_pieces` would form.
    ``same_weights``: ``assess`` judged the fit with the solver's weights.
    """
    analysis = getattr(state, "analysis", None)
    if same_weights and analysis is not None and analysis[0] is evaluation:
        return analysis[1], getattr(state, "reduction", None)
    return None, None


#: A group whose residuals are more than this many times its reference sigma (the stated one, or the
#: replicate scatter) makes the fit a misfit, unless another start reached the same minimum.
MISFIT_RATIO = 30.0
#: The same for a fit from a start the solver judged far off (its first-order starts went first): there
#: residuals this many times the reference that no second start reproduces mark a wrong minimum, the level
#: at which the ml solver itself takes a fit for one and tries another start (chi2/dof 100). Measured: joint
#: play of 0.1-0.3 mm from starts 200 mm off, 1.04-1.24; a wrong minimum from a start 1,000 mm off that
#: the noise estimate had made look good (its sigmas 8-10 times the replicate scatter), 15.9.
FAR_MISFIT_RATIO = 10.0
#: An estimated sigma above this fraction of the robot's size (lengths) is not an instrument's noise.
IMPLAUSIBLE_LENGTH = 1e-2
#: An estimated orientation sigma above this (radians, 1 degree) is not a tracker's noise.
IMPLAUSIBLE_ANGLE = float(np.radians(1.0))


def reference_sigmas(model: NoiseModel) -> dict[str, tuple[float, str]]:
    """Per group, the sigma its residuals are judged against and what it is.

    A stated group's stated sigma (rms over its rows); an estimated group's replicate scatter where
    replicates exist (above the rounding floor). Groups without either have no reference.
    """
    references = {}
    for group in model.groups:
        if not group.estimated:
            references[group.name] = (model.group_sigma(group),
                                      f"stated sigma ({group.source})")
        elif model.replicates.get(group.name, 0.0) > model.group_floor(group):
            references[group.name] = (model.replicates[group.name], "replicate scatter")
    return references


def misfit(model: NoiseModel, estimate: NoiseEstimate, evaluation: Evaluation, geometry: Geometry,
           confirmed: bool | None, hints: Sequence[str] = (), far: bool = False) -> str | None:
    """Why the final fit explains the readings far worse than the noise allows, or None.

    A misfit: a group's residual sigma (from :func:`variance_components`) more than
    :data:`MISFIT_RATIO` times its reference (:func:`reference_sigmas`), :data:`FAR_MISFIT_RATIO` times
    from a start judged far off (``far``), while no second start reached
    the same minimum (``confirmed`` False: a wrong local minimum is the likely cause; with one, the
    misfit is the model's or the data's, and a good fit of real data with unmodelled errors of a few
    tenths of a millimetre is not called one); or an estimated sigma that no instrument has (above
    :data:`IMPLAUSIBLE_LENGTH` times the robot's size, or :data:`IMPLAUSIBLE_ANGLE`). The message
    names the readings that dominate and what to try.

    Parameters
    ----------
    model : NoiseModel
    estimate : NoiseEstimate
        At the final fit.
    evaluation : Evaluation
        At the final fit (residuals).
    geometry : Geometry
        Its size and units, and its row names.
    confirmed : bool or None
        Another start converged to the same minimum; None for a method without restarts (the paper's),
        which is then judged by plausibility alone.
    hints : sequence of str
        What else points at a cause (:func:`zero_notes`), added to the message.
    far : bool
        The solver judged the start far off (the ml method's first-order starts went first).
    """
    units = geometry.units
    problems = []
    ratio = FAR_MISFIT_RATIO if far else MISFIT_RATIO
    for name, (reference, what) in reference_sigmas(model).items():
        sigma = estimate.sigmas.get(name, float("nan"))
        if confirmed is False and sigma > ratio * reference:
            group = next(g for g in model.groups if g.name == name)
            problems.append(f"the {name} residuals are {sigma / reference:.3g} times the {what} "
                            f"({_sigma_text(sigma, group, units)} against {_sigma_text(reference, group, units)})")
    above_noise = bool(problems)
    for group in model.estimated:
        sigma = estimate.sigmas.get(group.name, float("nan"))
        limit = IMPLAUSIBLE_ANGLE if group.angular else IMPLAUSIBLE_LENGTH * geometry.size
        if sigma > limit:
            problems.append(f"the {group.name} sigma the residuals give, {_sigma_text(sigma, group, units)}, is "
                            f"above any such instrument's noise ({_sigma_text(limit, group, units)})")
    if not problems:
        return None
    advice = ("a start estimate nearer the robot, or more iterations (--max-iterations)" if confirmed is False
              else "the model and the data (units, sensor kinds and zeros, which file holds which session)")
    if far and above_noise:
        problems.append(f"from a start this far off (its first-order start went first), residuals above "
                        f"{FAR_MISFIT_RATIO:g} times the noise that no second start reaches mark a wrong minimum")
    return (f"misfit: {'; '.join(problems)}; largest residuals: {dominant_rows(evaluation, geometry)}; "
            + "".join(f"{hint}; " for hint in hints)
            + f"try {advice}, and check the stated sigmas ('auto' estimates them)")


def unconverged_note(model: NoiseModel, estimate: NoiseEstimate) -> str:
    """What to try first after a fit that did not converge, before the hints its residuals give.

    A fit that stopped short (out of iterations, or stalled in a wrong minimum from a far start) has
    large residuals because its geometry is far off, more often than because the model leaves something
    out: the notes for a converged fit (an unmodelled error, a sensor's missing zero, outliers) come
    after this one, as what to check once the start is near. How far above the noise the fit stopped
    is said where a stated sigma or the replicate scatter measures the noise.

    Parameters
    ----------
    model : NoiseModel
    estimate : NoiseEstimate
        At the best fit.
    """
    ratios = [estimate.sigmas.get(name, float("nan")) / reference
              for name, (reference, _) in reference_sigmas(model).items()]
    ratios = [ratio for ratio in ratios if np.isfinite(ratio)]
    above = (f", its residuals {max(ratios):.3g} times the noise" if ratios and max(ratios) > MODEL_ERROR_RATIO
             else "")
    return (f"the fit did not converge{above}: a start too far from the robot is the likely cause; try a start "
            "estimate nearer the robot (every start up to 100 mm off the joints converged in the tests), or more "
            "iterations (--max-iterations); if the start is near, check what follows")


def dominant_rows(evaluation: Evaluation, geometry: Geometry, count: int = 3, rows=None) -> str:
    """The readings with the largest rms residual relative to the others of their kind, in words.

    ``rows`` (row positions of the layout, default all) limits the choice to one group's readings.
    A sensor whose residuals are mostly one constant (a displacement sensor read as a distance, or
    the reverse: its zero is missing or extra) is said so.
    """
    layout = RowLayout.of(geometry)
    residuals = np.where(evaluation.valid, evaluation.residuals, np.nan)
    with np.errstate(invalid="ignore"):
        rms = np.sqrt(np.nanmean(residuals**2, axis=0))
        mean = np.nanmean(residuals, axis=0)
    kinds = np.array(layout.kinds)
    typical = np.array([np.nanmedian(rms[kinds == kind]) for kind in kinds])
    with np.errstate(invalid="ignore", divide="ignore"):
        share = np.nan_to_num(rms / np.where(typical > 0, typical, 1.0))
    if rows is not None:
        share[np.setdiff1d(np.arange(share.size), rows)] = -np.inf
    words = []
    for row in np.argsort(-share, kind="stable")[:min(count, share.size if rows is None else len(rows))]:
        angular = layout.kinds[row] == "tracker-orientation"
        size = f"{np.degrees(rms[row]):.3g} degrees" if angular else f"{rms[row]:.3g} {geometry.units}"
        text = f"{layout.names[row]} rms {size}"
        if layout.kinds[row] == "sensor" and abs(mean[row]) > 0.9 * rms[row] and share[row] > 3:
            text += (f" (mostly a constant {mean[row]:+.4g} {geometry.units}: a displacement sensor given as a "
                     "distance, or the reverse? check its kind and zero)")
        words.append(text)
    return ", ".join(words)


def instrument_values(model: NoiseModel, values: dict[str, float]) -> dict:
    """Per-group values in the summary's per-instrument form, orientations in degrees.

    ``{"encoder": float, "sensor": float, "<tracker>": [position, degrees]}`` (a point tracker:
    ``[position]``); groups without a value are left out, a tracker's missing part is None.
    """
    table = {}
    for group in model.groups:
        if group.name not in values or group.stated_part:
            continue
        value = float(values[group.name])
        if group.instrument in ("encoder", "sensor"):
            table[group.instrument] = value
            continue
        parts = table.setdefault(group.instrument, [None] * (2 if any(
            g.angular and g.instrument == group.instrument for g in model.groups) else 1))
        parts[1 if group.angular else 0] = float(np.degrees(value)) if group.angular else value
    return table


#: A sensor whose zero of its own lies this many standard deviations from none is named (the paper
#: sequence, 5 µm encoders, 2 µm ball-bars, six draws, ml and paper methods, largest per fit: 1.0-2.0 on
#: correct data, 4.1-6.6 with joint play of 0.3 mm, 17.9-19.4 for a 25 mm zero missing from one ball-bar;
#: ``benchmarks/bench_misfit.py``).
ZERO_SIGNIFICANCE = 10.0
def missing_zeros(evaluation: Evaluation, weights: np.ndarray, geometry: Geometry, free_indices: np.ndarray,
                  precision: np.ndarray | None = None, information: Spectrum | None = None,
                  pieces: HatPieces | None = None) -> list[tuple[str, float, float]]:
    """Sensors whose readings fit far better with a zero of their own: a score test per sensor.

    A distance sensor reads ``|h + R s - t|``; a displacement sensor the same minus its zero. Given the
    wrong kind (or a wrong fixed zero), a sensor's readings are off by one constant, which the joints
    partly absorb. The test adds that constant, ``z_j``, as one more unknown at the solution: its column
    ``c`` (``-1 / sigma`` on the sensor's rows) taken off what the poses and parameters can absorb,
    ``R c`` (:func:`helmert_matrix`'s residual projector), gives the Gauss-Newton estimate
    ``z_j = -c^T R e / c^T R c`` (``e`` the weighted residuals; ``R e = e`` at the ml solution, not at
    the paper method's, whose geometry is not the errors-in-variables optimum) with std
    ``(c^T R c)^{-1/2}``; with the sigmas right, ``(z_j / std)^2`` is chi-square with one degree of
    freedom. A sensor more than :data:`ZERO_SIGNIFICANCE` std from zero is returned.

    Parameters
    ----------
    evaluation : Evaluation
        At the final fit, with the free-parameter Jacobian.
    weights : numpy.ndarray, shape (n, m)
        The fit's row weights (``1 / sigma``; 0 where missing).
    geometry : Geometry
        For the sensors' row names.
    free_indices : numpy.ndarray of int
        The fit's free parameters (``geometry.layout`` positions): a sensor whose zero is one is not tested.
    precision : numpy.ndarray, shape (c,), optional
        Prior equations' weights (see :func:`helmert_matrix`).
    information : Spectrum, optional
        Of the reduced information at ``weights``, when the solver has it (then not formed again).
    pieces : HatPieces, optional
        :func:`hat_pieces` of ``evaluation``, ``weights`` and ``precision`` when the caller has them
        (:attr:`SettledNoise.pieces`; then ``information`` is not used).

    Returns
    -------
    list of (str, float, float)
        ``(sensor, zero, std)``, length units, most significant first.
    """
    layout = RowLayout.of(geometry)
    fitted = {geometry.layout.names[k].split("~")[0] for k in free_indices}  # per-session copies too
    rows = np.array([k for k, kind in enumerate(layout.kinds)
                     if kind == "sensor" and f"{layout.names[k]}.zero" not in fitted], dtype=int)
    if not rows.size or evaluation.pose_jacobian is None:
        return []
    pieces = pieces or hat_pieces(evaluation, weights, precision, information)
    present, projector, parameters = pieces.present, pieces.projector, pieces.parameters
    inverse = covariance(pieces.information)
    residuals = np.einsum("nij,nj->ni", projector, np.where(present, evaluation.residuals * weights, 0.0))
    gradient = parameters.transpose_apply(residuals)  # P^T M e: 0 at the ml solution, not at the paper's
    columns = -np.where(present[:, rows], weights[:, rows], 0.0)  # c_j on sensor j's rows, (n, S)
    left = projector[:, :, rows] * columns[:, None, :]  # M_k c_j, (n, m, S)
    through = np.stack([parameters.transpose_apply(left[:, :, j]) for j in range(rows.size)], axis=1)  # (c, S)
    # one sensor at a time (the zeros of all sensors together are nearly what the joints can absorb)
    information = np.einsum("nij,nij->j", left, left) - np.einsum("cj,cd,dj->j", through, inverse, through)
    score = np.einsum("nij,ni->j", left, residuals) - through.T @ inverse @ gradient  # c_j^T R e
    tested = information > 0
    zeros = -score[tested] / information[tested]
    std = 1.0 / np.sqrt(information[tested])
    names = [layout.names[row] for row in rows[tested]]
    found = [(name, float(zero), float(sd)) for name, zero, sd in zip(names, zeros, std, strict=True)
             if abs(zero) > ZERO_SIGNIFICANCE * sd]
    return sorted(found, key=lambda item: -abs(item[1]) / item[2])


def zero_notes(found: list[tuple[str, float, float]], geometry: Geometry) -> list[str]:
    """:func:`missing_zeros` in words (one note, or none): which sensors to look at, the likeliest first.

    A zero missing from one sensor distorts the fit, so others may want a zero too; the one that wants
    it most (most standard deviations) is named first.
    """
    if not found:
        return []
    kinds = dict(zip(geometry.sensor_names, geometry.sensor_kinds, strict=True))
    first = found[0][0]
    cause = ("a displacement sensor given as a distance? (kind = \"displacement\" with sensor-zeros free fits its "
             "zero)" if kinds.get(first.split("~")[0], "distance") == "distance" else
             "a wrong fixed zero, or a distance sensor given as a displacement? (free sensor-zeros, or kind = "
             "\"distance\")")
    readings = ", ".join(f"{name} {zero:+.4g} {geometry.units} ({abs(zero) / std:.3g} std)"
                         for name, zero, std in found)
    return [f"a zero of its own would fit {'these sensors' if len(found) > 1 else 'this sensor'} far better than "
            f"the noise allows (what each reads off its modelled length at every pose, in standard deviations "
            f"from none): {readings}; check the kind and zero of {first} first: {cause}"]


#: A stated sigma this many times below its group's replicate scatter is said to be too small.
STATED_TOO_SMALL = 3.0


#: An estimated sigma this many times above its group's replicate scatter is an unmodelled error (a
#: fit with joint play of 0.1-0.3 mm on the paper sequence gives 1.03-1.29; a 25 mm zero missing
#: from one ball-bar, absorbed by the joints, gives 6.8).
MODEL_ERROR_RATIO = 3.0


def above_replicates(model: NoiseModel, estimate: NoiseEstimate, evaluation: Evaluation,
                     geometry: Geometry) -> list[str]:
    """Notes on estimated sigmas far above the scatter of the same readings taken twice.

    The fit then explains the readings worse than the instrument repeats them: something the model
    leaves out (a sensor's kind or zero, joint play, a unit) is larger than the noise, and the
    geometry has absorbed part of it. Not a misfit: real robots have such errors.

    Parameters
    ----------
    model : NoiseModel
    estimate : NoiseEstimate
        At the final fit.
    evaluation : Evaluation
        At the final fit (its residuals name the readings that dominate).
    geometry : Geometry
        Its units and row names.
    """
    notes = []
    for group in model.estimated:
        scatter = model.replicates.get(group.name, 0.0)
        sigma = estimate.sigmas.get(group.name, float("nan"))
        if scatter > model.group_floor(group) and sigma > MODEL_ERROR_RATIO * scatter:
            notes.append(f"the {group.name} residuals ({_sigma_text(sigma, group, geometry.units)}) are "
                         f"{sigma / scatter:.3g} times the scatter of repeated poses "
                         f"({_sigma_text(scatter, group, geometry.units)}): an unmodelled error larger than the "
                         f"noise (sensor kinds and zeros, joint play, units); largest residuals: "
                         f"{dominant_rows(evaluation, geometry, rows=np.unique(group.rows))}")
    return notes


def stated_below_replicates(model: NoiseModel, units: str = "mm") -> list[str]:
    """Notes on stated sigmas far below the scatter of the same readings taken twice.

    Such a sigma makes the fit trust that instrument more than its own repeatability allows.
    """
    notes = []
    for group in model.groups:
        scatter = model.replicates.get(group.name)
        if group.estimated or scatter is None:
            continue
        stated = model.group_sigma(group)
        if scatter > STATED_TOO_SMALL * stated:
            notes.append(f"the {group.name} readings repeat only to {_sigma_text(scatter, group, units)} at replicate "
                         f"poses, {scatter / stated:.3g} times the stated sigma {_sigma_text(stated, group, units)}: "
                         "'auto' estimates it")
    return notes
