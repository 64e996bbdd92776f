"""Identifiability and predicted uncertainty of a calibration, before (or after) measuring.

At a geometry and a set of poses, the calibration's errors-in-variables Fisher information is that
of the maximum-likelihood method: every limb and sensor equation weighted by its sigma, the poses
eliminated as nuisance parameters (:mod:`hexcal.model.schur`),

    H = sum_k  P_k^T P_k - P_k^T A_k (A_k^T A_k)^{-1} A_k^T P_k,

with ``A_k`` the weighted pose Jacobian and ``P_k`` the weighted parameter Jacobian of pose ``k``.
``H = J_r^T J_r`` for the *reduced* Jacobian ``J_r`` (the parameter Jacobian with the pose
directions projected out). Everything here derives from ``H``:

* the numerical rank (``identifiable``) and the unidentifiable directions, decided on ``H`` scaled to
  unit diagonal (:mod:`hexcal.model.uncertainty`);
* singular values and the observability indices of the *weighted, column-scaled* reduced Jacobian
  ``J_s = J_r D^{-1/2}``, ``D = diag(H)``: each column has unit norm, so the indices do not depend
  on the units of the parameters nor on the noise level. Over the ``L = rank`` nonzero singular
  values ``s_1 >= ... >= s_L`` of ``J_s`` and ``n`` poses:

  - O1 (Borm and Menq): ``(s_1 s_2 ... s_L)^(1/L) / sqrt(n)``,
  - O2: ``s_L / s_1``, the inverse condition number,
  - O3: ``s_L``, the smallest singular value,
  - O4 (noise amplification index, Nahvi and Hollerbach): ``s_L^2 / s_1``;

* the predicted standard deviations (``std``) and correlations: the inverse of ``H`` once the frame
  convention (:mod:`hexcal.model.frames`) holds six coordinates per free frame, exactly as
  :func:`hexcal.calibrate` reports them.

The directions the data cannot see are, for a free base frame (base joints and targets free), the six
rigid motions of every base-frame point, and likewise for the platform frame. They are reported in
that interpretable basis: each rigid-motion generator (the derivative of the parameter vector under
an infinitesimal translation or rotation of one frame) that lies in the null space of ``H`` is one
entry ("base frame rotation about z"); whatever null space remains is reported as further
combinations.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from .diagnostics import where
from .errors import DataError, UsageError
from .geometry import KINDS, LENGTH_UNITS, LIMBS, SESSION_SEPARATOR, Geometry, ParameterLayout, pack
from .kinematics import forward_kinematics
from .measurements import Measurements
from .model.evaluation import RowLayout, column_map, evaluate, row_sigmas, stack_sessions
from .model.frames import apply_base_transform, apply_platform_transform, check_convention
from .model.information import convention_information, information_spectrum
from .model.priors import prior_summary
from .model.sessions import SessionGeometry, as_starts
from .model.setup import ProblemSetup
from .model.uncertainty import Spectrum, describe_direction
from .rotation import wrap_angles
from .simulation import simulate
from .units import check_units

__all__ = ["Analysis", "analyze", "frame_generators", "has_no_readings", "joint_columns", "joint_std",
           "measured_poses"]

logger = logging.getLogger(__name__)

#: A rigid-motion generator counts as unidentifiable when at most this fraction of it (scaled
#: coordinates) lies outside the numerical null space.
_NULL_TOLERANCE = 1e-4
#: The least certain parameter is "poorly determined" when its std exceeds this many times the median.
_POOR_FACTOR = 3.0
_CORRELATIONS = 10
_AXES = ("x", "y", "z")


@dataclass(frozen=True, eq=False)
class Analysis:
    """What a set of poses can identify, and how well.

    Attributes
    ----------
    parameters : tuple of str
        The free parameters (covariance order).
    identifiable : int
        Numerical rank of the free set, before any frame convention.
    unidentifiable : list of dict
        One entry per null-space direction: ``{"label": str, "parameters": [{"parameter", "coefficient"},
        ...]}`` (the dominant parameters of a unit direction, parameter units).
    undetermined : list of list of dict
        Directions still undetermined once the frame convention holds its coordinates (normally
        none); the ``std`` along them is not meaningful.
    singular_values : numpy.ndarray, shape (c,)
        Of the weighted, column-scaled reduced Jacobian, descending (unit-free).
    covariance : numpy.ndarray, shape (c, c)
        Predicted covariance of the free parameters in the convention's frames, parameter units
        (radians for angles); zero rows and columns for the held parameters.
    held : tuple of str
        Parameters fixed by the frame convention.
    frame : str
        How the frames the data cannot see are fixed.
    poses : int
        Number of poses ``n_p``.
    readings_per_pose : int
        Sensor and tracker equations per pose ``n_r`` (beside the six encoders).
    sigmas : dict of str to float
        The noise assumed per equation (``l1`` .. ``l6``, sensor names, tracker components), length
        units (radians for tracker orientations).
    row_kinds : tuple of str
        ``"encoder"``, ``"sensor"``, ``"tracker-position"``, ``"tracker-orientation"`` per equation.
    units : str
    layout : ParameterLayout
        The layout that names ``parameters`` (with every later session's copies for several sessions):
        each one's kind and unit.
    joints : dict of str to float
        Per free joint (``limb3.base``, ``limb3.platform``): ``sqrt(trace)`` of its 3 x 3 position
        covariance, length units.
    planned : bool
        The data had no sensor or tracker reading at all (a plan, as ``design`` and ``plan`` write
        it): the prediction is for every reading at its poses taken.
    failed_poses : tuple of str
        Labels of the data's rows left out because forward kinematics failed (when the poses came
        from a Measurements).
    priors : dict
        Per free parameter with a prior: ``{"tolerance", "std", "share"}``, as in a calibration's
        summary (:func:`hexcal.model.priors.prior_summary`); ``covariance`` is then the
        posterior one, ``identifiable`` and ``unidentifiable`` still the data's alone.
    """

    parameters: tuple[str, ...]
    identifiable: int
    unidentifiable: list
    undetermined: list
    singular_values: np.ndarray
    covariance: np.ndarray
    held: tuple[str, ...]
    frame: str
    poses: int
    readings_per_pose: int
    sigmas: dict
    row_kinds: tuple[str, ...]
    units: str
    layout: ParameterLayout
    joints: dict
    planned: bool = False
    failed_poses: tuple[str, ...] = ()
    priors: dict = field(default_factory=dict)

    @property
    def std(self) -> np.ndarray:
        """Predicted standard deviation of each free parameter (c,), parameter units."""
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))

    def std_by_name(self) -> dict[str, float]:
        """``{name: sigma}`` in file units (length units; degrees for angles)."""
        return self.layout.file_values(self.parameters, self.std)

    @property
    def condition_number(self) -> float:
        """``s_1 / s_L`` over the identifiable singular values (inf when nothing is identifiable)."""
        kept = self.singular_values[:self.identifiable]
        return float(kept[0] / kept[-1]) if kept.size and kept[-1] > 0 else float("inf")

    @property
    def observability(self) -> dict[str, float]:
        """Indices O1 (Borm-Menq), O2 (inverse condition), O3 (smallest), O4 (noise amplification).

        Computed on the identifiable singular values of the weighted, column-scaled reduced
        Jacobian (see the module docstring); all 0 when nothing is identifiable.
        """
        kept = self.singular_values[:self.identifiable]
        if not kept.size or kept[-1] <= 0:
            return {"O1": 0.0, "O2": 0.0, "O3": 0.0, "O4": 0.0}
        largest, smallest = float(kept[0]), float(kept[-1])
        return {"O1": float(np.exp(np.mean(np.log(kept))) / np.sqrt(self.poses)),
                "O2": smallest / largest, "O3": smallest, "O4": smallest**2 / largest}

    @property
    def count_rule(self) -> dict:
        """The paper's Eq. 3.13, ``n_r (n_p - 6) > 36``, and whether it holds."""
        value = self.readings_per_pose * (self.poses - 6)
        return {"rule": "n_r (n_p - 6) > 36", "n_r": self.readings_per_pose, "n_p": self.poses,
                "value": value, "holds": bool(value > 36)}

    def correlations(self, count: int = _CORRELATIONS) -> list[dict]:
        """The ``count`` most strongly correlated parameter pairs, ``{"a", "b", "correlation"}``."""
        std = self.std
        known = np.flatnonzero(std > 0)
        if known.size < 2:
            return []
        block = self.covariance[np.ix_(known, known)] / std[known, None] / std[None, known]
        first, second = np.triu_indices(known.size, k=1)
        values = block[first, second]
        order = np.argsort(-np.abs(values), kind="stable")[:count]
        return [{"a": self.parameters[known[first[k]]], "b": self.parameters[known[second[k]]],
                 "correlation": round(float(values[k]), 6)} for k in order]

    @property
    def worst_joint(self) -> tuple[str, float] | None:
        """The free joint with the largest position std, and that std (None when no joint is free)."""
        if not self.joints:
            return None
        name = max(self.joints, key=self.joints.get)
        return name, self.joints[name]

    def verdict(self) -> str:
        """One plain-language line, e.g. ``36 of 36 identifiable; worst joint ±0.10 mm at 1 µm noise; ...``."""
        total = len(self.parameters)
        parts = [f"{self.identifiable} of {total} identifiable"]
        frames = [e["frame"] for e in self.unidentifiable if e["frame"]]
        if frames:
            sides = sorted(set(frames), key=("base", "platform").index)
            parts[0] += (f" ({len(frames)} rigid motions of the {' and '.join(sides)} "
                         f"frame{'s' if len(sides) > 1 else ''}, fixed by the frame convention)")
        if self.undetermined:
            parts.append(f"{len(self.undetermined)} direction(s) not determined by these poses "
                         "(see unidentifiable); the std along them is not meaningful")
        noise = _noise(self.sigmas, self.row_kinds, self.units)
        if self.worst_joint is not None:
            name, value = self.worst_joint
            parts.append(f"worst joint {name} ±{value:.2g} {self.units} at {noise} noise")
        # compare like with like: the parameters of one kind, the lengths (joints, offsets, sensor and
        # tracker points, displacement-sensor zeros) unless there are none, then the angles, then the scales
        layout = self.layout
        by_kind: dict[str, dict[str, float]] = {}
        for name, value in self.std_by_name().items():
            if value > 0:
                by_kind.setdefault(layout.kind(name), {})[name] = value
        kind = next((k for k in KINDS if k in by_kind), None)
        if kind is not None:
            known = by_kind[kind]
            name = max(known, key=known.get)
            unit = layout.unit(name, angles="deg")
            value = f"±{known[name]:.2g}{' ' + unit if unit else ''}"
            if known[name] > _POOR_FACTOR * float(np.median(list(known.values()))):
                parts.append(f"{name} poorly determined ({value})")
            else:
                parts.append(f"least certain {name} ({value})")
        if not self.count_rule["holds"]:
            parts.append(f"the paper's count rule {self.count_rule['rule']} fails "
                         f"({self.count_rule['value']})")
        if self.planned:
            parts.append("no sensor reading yet: predicted as if every one at these poses will be taken")
        return "; ".join(parts)

    def to_dict(self) -> dict:
        """The ``hexcal analyze --json`` object (std in file units: length units, degrees)."""
        worst = self.worst_joint
        return {
            "parameters": list(self.parameters),
            "identifiable": self.identifiable,
            "unidentifiable": self.unidentifiable,
            "undetermined": self.undetermined,
            "std": self.std_by_name(),
            "singular_values": [float(s) for s in self.singular_values],
            "condition_number": self.condition_number,
            "observability": self.observability,
            "count_rule": self.count_rule,
            "correlations": self.correlations(),
            "worst_joint": None if worst is None else worst[0],
            "worst_joint_std": None if worst is None else worst[1],
            "joint_std": dict(self.joints),
            "frame": self.frame,
            "held": list(self.held),
            "poses": self.poses,
            "units": self.units,
            "sigmas": dict(self.sigmas),
            "planned": self.planned,
            "failed_poses": list(self.failed_poses),
            **({"priors": self.priors} if self.priors else {}),
            "verdict": self.verdict(),
        }


_KIND_NAMES = {"encoder": "encoders", "sensor": "sensors", "tracker-position": "tracker positions",
               "tracker-orientation": "tracker orientations"}


def _noise(sigmas: dict, kinds: tuple[str, ...], units: str) -> str:
    """``'1 µm'`` when every equation has that sigma, else ``'encoders 1 µm, sensors 2 µm, ...'``."""
    def show(value: float, kind: str) -> str:
        if kind == "tracker-orientation":
            return f"{np.degrees(value):.3g} deg"
        millimetres = value * LENGTH_UNITS[units]
        return f"{millimetres * 1000:.3g} µm" if millimetres < 1 else f"{millimetres:.3g} mm"

    by_kind: dict[str, set] = {}
    for value, kind in zip(sigmas.values(), kinds, strict=True):
        by_kind.setdefault(kind, set()).add(value)
    if len(set().union(*by_kind.values())) == 1 and "tracker-orientation" not in by_kind:
        return show(next(iter(sigmas.values())), "encoder")
    return ", ".join(f"{_KIND_NAMES[kind]} {'/'.join(show(v, kind) for v in sorted(values))}"
                     for kind, values in by_kind.items())


def frame_generators(geometry: Geometry) -> tuple[tuple[str, ...], np.ndarray]:
    """The 12 rigid-motion generators of the base and platform frames, as full parameter vectors.

    Generator ``k`` is the derivative of the packed parameter vector when the frame moves by an
    infinitesimal translation along, or rotation about, a frame axis (every base-frame point ``x``
    moves by ``e`` or by ``e x x``; tracker frames and tools with it). Computed by central
    differences of :func:`~hexcal.model.frames.apply_base_transform` and
    :func:`~hexcal.model.frames.apply_platform_transform`, exact for points (a rigid motion is
    affine in its parameters) and to ``O(1e-12)`` for tracker angles.

    Returns
    -------
    labels : tuple of str, length 12
        ``"base frame translation along x"`` ... ``"platform frame rotation about z"``.
    generators : numpy.ndarray, shape (len(geometry.layout), 12)
        Parameter units per unit translation (length units) or per radian.

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> g = example_geometry()
    >>> labels, generators = frame_generators(g)
    >>> labels[5], bool(np.isclose(generators[g.layout.index("limb1.base.y"), 5], g.base_joints[0, 0]))
    ('base frame rotation about z', True)
    """
    if isinstance(geometry, SessionGeometry):
        return _session_frame_generators(geometry)
    reference = pack(geometry)
    triples = np.flatnonzero(geometry.layout.angular).reshape(-1, 3)  # alpha, beta, gamma of each frame and tool
    labels, columns = [], []
    for side, move in (("base", apply_base_transform), ("platform", apply_platform_transform)):
        for axis in range(6):
            kind = "translation along" if axis < 3 else "rotation about"
            labels.append(f"{side} frame {kind} {_AXES[axis % 3]}")
            step = 1e-6 * (geometry.size if axis < 3 else 1.0)
            delta = np.zeros(6)
            delta[axis] = step
            plus, minus = (_nearest_angles(pack(move(geometry, None, d)[0]), reference, triples)
                           for d in (delta, -delta))
            columns.append((plus - minus) / (2 * step))
    generators = np.stack(columns, axis=1)
    generators[np.abs(generators) < 1e-9 * np.abs(generators).max()] = 0.0
    return tuple(labels), generators


def _session_frame_generators(geometry: SessionGeometry) -> tuple[tuple[str, ...], np.ndarray]:
    """:func:`frame_generators` of several sessions: each session's own frames, then all sessions' together.

    ``"layout 2 base frame rotation about z"`` moves the second session's per-session parameters only
    (a rigid motion the data cannot see when every free base-frame quantity is per session);
    ``"base frame rotation about z"`` moves every session's base frame at once.
    """
    size = len(geometry.layout)
    own_labels, own, together = [], [], np.zeros((size, 12))
    per_session = np.zeros(len(geometry.one_session_layout), dtype=bool)
    per_session[geometry.one_session_layout.indices(geometry.per_session)] = True
    for k, part in enumerate(geometry.split()):
        labels, generators = frame_generators(part)
        columns = geometry.session_positions[k]
        together[columns] = generators  # shared parameters: the same values from every session
        mine = np.zeros((size, 12))
        mine[columns[per_session]] = generators[per_session]
        own_labels += [f"layout {k + 1} {label}" for label in labels]
        own.append(mine)
    return (*own_labels, *labels), np.concatenate([*own, together], axis=1)


def _nearest_angles(values: np.ndarray, reference: np.ndarray, triples) -> np.ndarray:
    """``values`` with each Euler triple replaced by its equivalent nearest to ``reference``.

    ``(alpha, beta, gamma)`` and ``(pi - alpha, beta + pi, gamma + pi)`` give the same rotation (and
    each angle is defined modulo 2 pi); a re-expressed tracker frame comes back in the principal
    branch, which need not be the one the geometry uses.
    """
    values = values.copy()
    for index in triples:
        alpha, beta, gamma = values[index]
        options = [wrap_angles(values[index] - reference[index]),
                   wrap_angles(np.array([np.pi - alpha, beta + np.pi, gamma + np.pi]) - reference[index])]
        values[index] = reference[index] + min(options, key=lambda change: float(np.abs(change).sum()))
    return values


def _label_null_space(geometry: Geometry, free_indices: np.ndarray, rank_spectrum: Spectrum) -> list[dict]:
    """The null space of the free set as rigid-motion generators first, then the remaining combinations."""
    names = list(geometry.layout.names_of(free_indices))
    null = rank_spectrum.vectors[:, rank_spectrum.rank:]  # orthonormal, scaled coordinates
    if null.shape[1] == 0:
        return []
    labels, generators = frame_generators(geometry)
    outside = np.setdiff1d(np.arange(len(geometry.layout)), free_indices)
    entries, accepted = [], []
    for label, generator in zip(labels, generators.T, strict=True):
        if np.any(generator[outside] != 0) or len(accepted) == null.shape[1] or not np.any(generator[free_indices]):
            continue  # it moves a fixed parameter (or the null space is used up): not a null direction
        scaled = generator[free_indices] * rank_spectrum.scale
        scaled = scaled / np.linalg.norm(scaled)
        if np.linalg.norm(scaled - null @ (null.T @ scaled)) > _NULL_TOLERANCE:
            continue
        if accepted:  # several layouts: all sessions' frames together may be the sum of each one's
            basis, _ = np.linalg.qr(np.stack(accepted, axis=1))
            if np.linalg.norm(scaled - basis @ (basis.T @ scaled)) <= _NULL_TOLERANCE:
                continue
        accepted.append(scaled)
        direction = generator[free_indices] / np.linalg.norm(generator[free_indices])
        entries.append({"label": label, "frame": label.split()[-5],
                        "parameters": describe_direction(direction, names)})
    remaining = null
    if accepted:
        basis, _ = np.linalg.qr(np.stack(accepted, axis=1))
        remaining = null - basis @ (basis.T @ null)
    vectors, values, _ = np.linalg.svd(remaining, full_matrices=False)
    for k in np.flatnonzero(values > 0.5)[:null.shape[1] - len(accepted)]:
        direction = vectors[:, k] / rank_spectrum.scale
        direction /= np.linalg.norm(direction)
        entries.append({"label": f"combination {k + 1} not determined by the poses", "frame": None,
                        "parameters": describe_direction(direction, names)})
    return entries


def joint_columns(names, groups) -> dict[str, np.ndarray]:
    """Per free joint (``limb3.base``, ``limb3.platform``), the positions of its coordinates in ``names``.

    Parameters
    ----------
    names : sequence of str
        Parameter names; a coordinate that is not among them (e.g. held by a frame convention) is
        left out of its joint.
    groups : sequence of str
        Free groups; joints of ``base`` and ``platform`` are listed.

    Examples
    --------
    >>> joint_columns(["limb1.base.y", "limb1.base.z", "limb2.base.x"], ["base"])["limb1.base"]
    array([0, 1])
    """
    names = list(names)
    position = {n: k for k, n in enumerate(names)}
    # a later session's copies (limb3.base.x~2) make joints of their own (limb3.base~2)
    sessions = sorted({int(n.split(SESSION_SEPARATOR)[1]) for n in names if SESSION_SEPARATOR in n})
    suffixes = ["", *(f"{SESSION_SEPARATOR}{k}" for k in sessions)]
    columns = {}
    for suffix in suffixes:
        for side in ("base", "platform"):
            if side in groups:
                for limb in range(1, LIMBS + 1):
                    coordinates = [position[n] for n in (f"limb{limb}.{side}.{a}{suffix}" for a in _AXES)
                                   if n in position]
                    if suffix and not coordinates:
                        continue
                    columns[f"limb{limb}.{side}{suffix}"] = np.array(coordinates, dtype=int)
    return columns


def joint_std(names, covariance: np.ndarray, groups) -> dict[str, float]:
    """``sqrt(trace)`` of each free joint's 3 x 3 position covariance, ``{"limb3.base": sigma}``.

    Parameters
    ----------
    names : sequence of str
        Parameter names in covariance order.
    covariance : numpy.ndarray, shape (c, c)
    groups : sequence of str
        Free groups; joints of ``base`` and ``platform`` are reported.
    """
    variances = np.clip(np.diag(covariance), 0.0, None)
    return {joint: float(np.sqrt(variances[index].sum())) for joint, index in joint_columns(names, groups).items()}


def has_no_readings(data: Measurements) -> bool:
    """Whether ``data`` holds encoder readings only: every sensor and tracker cell empty (a plan)."""
    return not (np.any(np.isfinite(data.sensors)) or any(np.any(np.isfinite(v)) for v in data.trackers.values()))


def measured_poses(geometry: Geometry, data: Measurements) -> tuple[np.ndarray, Measurements, np.ndarray]:
    """The poses of the data's rows: forward kinematics of their encoder readings, along the sequence.

    Returns
    -------
    poses : numpy.ndarray, shape (k, 6)
        Of the rows whose forward kinematics converged; length units and radians.
    kept : Measurements
        Those rows of ``data``.
    failed : numpy.ndarray of int
        The rows left out (DataError when that is every row).
    """
    fk = forward_kinematics(geometry, data.encoders, sequence=True)
    failed = np.flatnonzero(~fk.converged)
    if failed.size == data.count:
        raise DataError(f"{data.source or 'data'}: forward kinematics failed for every pose ({fk.describe()})")
    return fk.poses[fk.converged], data.subset(fk.converged), failed


def _readings(geometry: Geometry, poses: np.ndarray, data: Measurements | None) -> tuple[Measurements, bool]:
    """The data as given (its missing readings masked), or every reading at ``poses`` and whether planned.

    Data without any sensor or tracker reading is a plan whose readings are still to be taken:
    leaving all of them out would leave nothing to predict.
    """
    if data is None:
        return simulate(geometry, poses), False
    data.check_matches(geometry)
    check_units(geometry, data)
    if data.count != len(poses):
        raise DataError(f"{data.source or 'data'}: {data.count} rows for {len(poses)} poses")
    if has_no_readings(data):
        return simulate(geometry, poses), True
    return data, False


def analyze(geometry: Geometry | Sequence[Geometry], poses, free, sigma_encoder: float | None = None,
            sigma_sensor: float | None = None, data: Measurements | Sequence[Measurements] | None = None, *,
            fix=(), prior: Mapping | None = None, frame: str = "paper",
            frame_joints: tuple[int, int, int] = (1, 2, 3), per_session: Sequence[str] = ()) -> Analysis:
    """Identifiability and predicted uncertainty of calibrating ``free`` from readings at ``poses``.

    Parameters
    ----------
    geometry : Geometry or sequence of Geometry
        The robot (its nominal or calibrated geometry): where the Jacobians are evaluated. Several
        sessions (layouts, :mod:`hexcal.model.sessions`): one geometry per session, with
        ``poses`` (and ``data``) one per session too, as :func:`hexcal.calibrate` takes them.
    poses : array_like, shape (n, 6), or Measurements (or a sequence of them, one per session)
        The poses, length units and radians (e.g. forward kinematics of the data's encoders). A
        :class:`Measurements` (as :func:`hexcal.calibrate` takes it) stands for its readings at the
        poses forward kinematics gives from its encoders (rows where it fails are left out, with a
        warning), as ``hexcal analyze`` does.
    free : str or sequence of str
        Parameter groups (and single parameters) to calibrate, as for :func:`hexcal.calibrate`.
    sigma_encoder, sigma_sensor : float, optional
        Reading noise in length units; default: the geometry's stated sigma, else 1 µm.
    data : Measurements, optional
        The readings taken at ``poses``: only which of them are missing matters (those equations
        are left out). Default: every reading present. Data with no sensor or tracker reading at
        all is a plan: predicted with every reading taken (``Analysis.planned``).
    fix : str or sequence of str
        Groups or single parameters of ``free`` held fixed, as for :func:`hexcal.calibrate`.
    prior : mapping, optional
        Tolerances beside or over the geometry's ``tolerances``, as for :func:`hexcal.calibrate`: the
        covariance is then the posterior one (``priors`` says how much each prior decided).
    frame : {"paper", "start"}
        Frame convention for the std, as in :func:`hexcal.calibrate` (``"start"``: frames kept
        where ``geometry`` has them).
    frame_joints : (int, int, int)
        Joints ``a, b, c`` of the paper convention.
    per_session : sequence of str
        With several sessions: the groups with one value per session, as for :func:`hexcal.calibrate`
        (a later session's parameters are named ``limb1.base.x~2``).

    Returns
    -------
    Analysis

    Examples
    --------
    >>> from hexcal.examples import example_geometry
    >>> from hexcal.simulation import paper_sequence
    >>> g = example_geometry()
    >>> result = analyze(g, paper_sequence(g, steps=5, repeats=1), "base,platform")
    >>> result.identifiable, len(result.parameters), result.count_rule["holds"]
    (36, 36, True)
    """
    if isinstance(geometry, Geometry):
        geometries, pose_sets, data_sets = [geometry], [poses], [data]
    else:
        geometries = as_starts(geometry)
        pose_sets = [poses] if isinstance(poses, Measurements) else list(poses)
        data_sets = [None] * len(geometries) if data is None else [data] if isinstance(data, Measurements) \
            else list(data)
        if not geometries or not (len(geometries) == len(pose_sets) == len(data_sets)):
            raise UsageError(f"{len(geometries)} geometries, {len(pose_sets)} pose sets and {len(data_sets)} data "
                             "sets: give one of each per session")
    check_convention(frame, frame_joints)  # before the forward kinematics of the sessions' readings
    sessions = [_session_inputs(*inputs) for inputs in zip(geometries, pose_sets, data_sets, strict=True)]
    setup = ProblemSetup.of(geometries, len(geometries), free, fix, per_session=per_session, frame=frame,
                            frame_joints=frame_joints)
    work, free_indices, names = setup.work, setup.free_indices, setup.names
    readings, session = stack_sessions([readings for _, readings, _, _ in sessions])
    poses = np.concatenate([session_poses for session_poses, _, _, _ in sessions])
    sigmas = row_sigmas(work, sigma_encoder, sigma_sensor)
    evaluation = evaluate(work, poses, readings, column_map(work, free_indices), session=session)
    weights = evaluation.valid / sigmas
    rank_spectrum = information_spectrum(evaluation, weights)
    equations = setup.prior(prior)
    fixed = convention_information(work, work, poses, readings, free_indices, weights, setup.fix, session,
                                   prior_precision=None if equations is None else equations.precision)
    kept_names = [n for n in names if n not in fixed.held]
    rows = RowLayout.of(work)
    failed = [label if len(sessions) == 1 else f"{k + 1}:{label}"
              for k, (_, _, _, labels) in enumerate(sessions) for label in labels]
    return Analysis(
        parameters=names, identifiable=rank_spectrum.rank,
        unidentifiable=_label_null_space(work, free_indices, rank_spectrum),
        undetermined=[describe_direction(d, kept_names) for d in fixed.undetermined.T],
        singular_values=np.sqrt(np.clip(rank_spectrum.values, 0.0, None)),
        covariance=fixed.covariance, held=fixed.held, frame=fixed.frame, poses=len(poses),
        readings_per_pose=len(rows) - LIMBS,
        sigmas={n: float(s) for n, s in zip(rows.names, sigmas, strict=True)}, row_kinds=rows.kinds,
        units=work.units, layout=work.layout,
        joints=joint_std(names, fixed.covariance, work.layout.groups_of(free_indices)),
        planned=any(planned for _, _, planned, _ in sessions), failed_poses=tuple(failed),
        priors=prior_summary(work.layout, names, equations, fixed.covariance))


def _session_inputs(geometry: Geometry, poses, data: Measurements | None):
    """One session's ``(poses (n, 6), readings, planned, failed labels)`` from :func:`analyze`'s arguments."""
    if not isinstance(geometry, Geometry):
        raise UsageError(f"geometry: expected a Geometry (hexcal.load_geometry), got {type(geometry).__name__}")
    if data is not None and not isinstance(data, Measurements):
        raise UsageError(f"data: expected Measurements (hexcal.load_measurements) or None, got "
                         f"{type(data).__name__}")
    failed_labels = ()
    if isinstance(poses, Measurements):
        if data is not None:
            raise UsageError("poses: Measurements given both as poses and as data; give them once")
        measured = poses
        measured.check_matches(geometry)
        check_units(geometry, measured)  # before the forward kinematics that readings in other units would fail
        poses, data, failed = measured_poses(geometry, measured)
        if failed.size:
            logger.warning("forward kinematics failed for %d of %d poses, left out: %s", failed.size,
                           measured.count, where(measured, failed))
        failed_labels = tuple(measured.labels[k] for k in failed)
    try:
        poses = np.asarray(poses, dtype=float)
    except (TypeError, ValueError) as error:
        raise UsageError(f"poses: expected an array of shape (n, 6) or Measurements, got "
                         f"{type(poses).__name__}") from error
    if poses.ndim != 2 or poses.shape[1] != 6 or not np.all(np.isfinite(poses)) or not len(poses):
        raise UsageError(f"poses: expected finite values of shape (n, 6), n >= 1, got shape {poses.shape}")
    readings, planned = _readings(geometry, poses, data)
    return poses, readings, planned, failed_labels
