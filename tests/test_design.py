"""Pose design: per-pose information, feasibility, selection, and the gain over the paper's sequence."""

import numpy as np
import pytest

from hexcal.analysis import analyze
from hexcal.design import (
    JOINT_ANGLE_MARGIN,
    candidate_poses,
    check_poses,
    design_poses,
    information_factors,
    leg_condition,
    pose_limits,
    segment_distances,
    select_poses,
)
from hexcal.errors import UsageError
from hexcal.kinematics import encoder_readings, leg_jacobian
from hexcal.model.evaluation import column_map, evaluate, row_sigmas
from hexcal.model.schur import reduce_poses
from hexcal.rotation import rotation_matrix
from hexcal.simulation import outside_strokes, paper_sequence, random_poses, simulate


@pytest.fixture(scope="module")
def pool(freehex):
    return candidate_poses(freehex, 800, rng=5)


@pytest.fixture(scope="module")
def paper_worst(freehex):
    return analyze(freehex, paper_sequence(freehex), "base,platform").worst_joint[1]


def test_factors_sum_to_the_reduced_information(freehex, rng):
    poses = random_poses(freehex, 30, rng=rng, position_range=20.0, angle_range=0.1)
    information = information_factors(freehex, poses, "base,platform")
    assert information.factors.shape == (30, 3, 36)
    data = simulate(freehex, poses)
    indices = freehex.layout.indices(("base", "platform"))
    evaluation = evaluate(freehex, poses, data, column_map(freehex, indices))
    weights = 1.0 / row_sigmas(freehex)
    reduced = reduce_poses(evaluation.pose_jacobian * weights[:, None],
                           evaluation.parameter_jacobian * weights[:, None]).information
    assert np.allclose(information.information, reduced, rtol=1e-9, atol=1e-9 * np.abs(reduced).max())


def test_factors_leave_out_the_held_frame_coordinates(freehex, rng):
    poses = random_poses(freehex, 40, rng=rng, position_range=20.0, angle_range=0.1)
    information = information_factors(freehex, poses, "base,platform,sensors,targets")
    assert len(information.parameters) == 54 - 12
    assert "limb1.base.x" not in information.parameters
    assert information.joints["limb1.base"].size == 0 and information.joints["limb3.base"].size == 2
    analysis = analyze(freehex, poses, "base,platform,sensors,targets")
    covariance = np.linalg.inv(information.information)
    kept = [analysis.parameters.index(n) for n in information.parameters]
    assert np.allclose(np.sqrt(np.diag(covariance)), analysis.std[kept], rtol=1e-6)


def test_check_poses_strokes_and_joint_angles(freehex, rng):
    poses = rng.uniform(-1, 1, size=(200, 6)) * [60, 60, 60, 0.3, 0.3, 0.3]
    check = check_poses(freehex, poses)
    assert np.array_equal(check.outside.any(axis=1), outside_strokes(freehex, encoder_readings(freehex, poses)))
    assert np.allclose(check.readings, encoder_readings(freehex, poses))
    # joint angles by hand: the limb vector against base Z and platform Z
    k = 7
    rotation = rotation_matrix(poses[k, 3:])
    limbs = poses[k, :3] + freehex.platform_joints @ rotation.T - freehex.base_joints
    limbs /= np.linalg.norm(limbs, axis=1, keepdims=True)
    assert np.allclose(check.joint_angles[k, :, 0], np.degrees(np.arccos(limbs[:, 2])))
    assert np.allclose(check.joint_angles[k, :, 1], np.degrees(np.arccos(limbs @ rotation[:, 2])))
    messages = check.problems(freehex, [f"p{j}" for j in range(len(poses))])
    assert len(messages) == int(np.sum(~check.ok))
    first = int(np.flatnonzero(check.outside.any(axis=1))[0])
    limb = int(np.flatnonzero(check.outside[first])[0])
    assert any(m.startswith(f"pose p{first}: limb {limb + 1} reads") and "outside its stroke [0, 60]" in m
               for m in messages)


def test_leg_condition_is_unit_free(freehex):
    poses = paper_sequence(freehex, steps=3, repeats=1)
    lengths = ("base_joints", "platform_joints", "offsets", "sensor_platform_points", "sensor_base_points")
    metres = freehex.replace(**{name: getattr(freehex, name) / 1000 for name in lengths}, strokes=None, units="m")
    scaled = poses.copy()
    scaled[:, :3] /= 1000
    assert np.allclose(leg_condition(freehex, poses), leg_condition(metres, scaled))
    jacobian = leg_jacobian(freehex, poses[0])
    jacobian[:, 3:] /= freehex.size
    assert leg_condition(freehex, poses[:1])[0] == pytest.approx(np.linalg.cond(jacobian))


def test_candidates_are_feasible_and_reachable_from_home(freehex, pool):
    assert len(pool) > 250  # of 800 drawn: the others break the default joint-angle limit (47.5 degrees)
    assert check_poses(freehex, pool, max_joint_angle=90.0).joint_angles.max() <= 47.5
    readings = encoder_readings(freehex, pool)
    assert not np.any(outside_strokes(freehex, readings))
    assert np.all(leg_condition(freehex, pool) <= 100.0)
    assert np.array_equal(pool[0], np.zeros(6))
    assert np.ptp(readings, axis=0).min() > 50  # spread over the strokes (0-60)


def test_exchange_improves_on_greedy(freehex, pool):
    information = information_factors(freehex, pool, "base,platform")
    greedy = select_poses(information, 30, "worst-joint", passes=0)
    exchanged = select_poses(information, 30, "worst-joint")
    assert len(set(exchanged.tolist())) == 30
    worst = [analyze(freehex, pool[s], "base,platform").worst_joint[1] for s in (greedy, exchanged)]
    assert worst[1] < worst[0]


def test_design_beats_the_paper_sequence_and_keeps_to_the_strokes(freehex, paper_worst):
    design = design_poses(freehex, 60, "base,platform", rng=1)
    assert design.poses.shape == (60, 6)
    assert np.allclose(design.readings, encoder_readings(freehex, design.poses))
    assert not np.any(outside_strokes(freehex, design.readings))
    assert np.all(check_poses(freehex, design.poses).ok)
    ratio = paper_worst / design.analysis.worst_joint[1]
    assert ratio >= 5  # the target, within the default limits; measured 33 (0.015 mm against 0.50 mm)


@pytest.mark.parametrize("criterion", ["D", "A"])
def test_other_criteria_also_beat_the_paper_sequence(freehex, paper_worst, criterion):
    design = design_poses(freehex, 40, "base,platform", rng=2, criterion=criterion, candidates=800)
    assert paper_worst / design.analysis.worst_joint[1] >= 5


def test_joint_angle_limit_is_respected(freehex):
    design = design_poses(freehex, 20, "base", rng=3, candidates=1500, max_joint_angle=45.0)
    assert check_poses(freehex, design.poses).joint_angles.max() <= 45.0
    assert design.analysis.identifiable == 18


def test_design_errors(freehex, pool):
    information = information_factors(freehex, pool, "base,platform")
    with pytest.raises(UsageError, match="at least 12 poses"):
        select_poses(information, 5)
    with pytest.raises(UsageError, match="criterion"):
        select_poses(information, 20, "E")
    with pytest.raises(UsageError, match="worst-joint criterion needs"):
        select_poses(information_factors(freehex, pool, "offsets"), 20)
    with pytest.raises(UsageError, match="feasible candidates"):
        select_poses(information, len(pool) + 1)
    with pytest.raises(UsageError, match="count"):
        design_poses(freehex, 0, "base")


def test_unknown_strokes_fall_back_to_the_default_box(freehex, caplog):
    robot = freehex.replace(strokes=None)
    with caplog.at_level("WARNING", logger="hexcal"):
        pool = candidate_poses(robot, 200, rng=4)
    assert "stroke of limb(s) 1, 2, 3, 4, 5, 6 unknown" in caplog.text
    assert len(pool) > 150 and np.abs(pool[:, 3:]).max() <= np.radians(5.0)


def test_designed_poses_calibrate_better_in_practice(freehex, freehex_start):
    """Realised, not only predicted: the joint errors of noisy calibrations, designed poses vs the paper's."""
    from hexcal.calibration import calibrate
    from hexcal.geometry import pack

    rng = np.random.default_rng(8)
    designed = design_poses(freehex, 60, "base,platform", rng=1, candidates=1000).poses
    indices = freehex.layout.indices(["base", "platform"])
    worst = []
    for poses, start in ((paper_sequence(freehex), freehex), (designed, freehex_start)):
        errors = []
        for _ in range(15):
            result = calibrate(start, simulate(freehex, poses, 0.001, 0.001, rng), free="base,platform")
            assert result.converged
            errors.append(pack(result.geometry)[indices] - pack(freehex)[indices])
        joint_variance = np.mean(np.square(errors), axis=0).reshape(12, 3).sum(axis=1)
        worst.append(np.sqrt(joint_variance.max()))
    assert worst[0] / worst[1] >= 5  # measured 55 (0.41 mm against 0.0075 mm)


def test_segment_distances_match_a_dense_search(rng):
    starts_a, starts_b = rng.normal(size=(2, 40, 3))
    ends_a, ends_b = starts_a + rng.normal(size=(40, 3)), starts_b + rng.normal(size=(40, 3))
    ends_b[:5] = starts_b[:5] + 2.0 * (ends_a[:5] - starts_a[:5])  # parallel pairs
    computed = segment_distances(starts_a, ends_a, starts_b, ends_b)
    fractions = np.linspace(0.0, 1.0, 401)
    for k in range(40):
        on_a = starts_a[k] + fractions[:, None] * (ends_a[k] - starts_a[k])
        on_b = starts_b[k] + fractions[:, None] * (ends_b[k] - starts_b[k])
        searched = np.linalg.norm(on_a[:, None] - on_b[None], axis=-1).min()
        assert computed[k] <= searched + 1e-12
        assert computed[k] >= searched - 0.01 * (np.linalg.norm(ends_a[k] - starts_a[k])
                                                 + np.linalg.norm(ends_b[k] - starts_b[k]))


def test_default_joint_angle_limit_is_the_zero_pose_s_plus_the_margin(freehex):
    # the zero pose's joint angles by hand: limb vectors against the base (and platform) Z axis
    limbs = freehex.platform_joints - freehex.base_joints
    home = np.degrees(np.arccos(limbs[:, 2] / np.linalg.norm(limbs, axis=1))).max()
    limits = pose_limits(freehex)
    assert limits.max_joint_angle == pytest.approx(home + JOINT_ANGLE_MARGIN)
    assert limits.joint_angle_source == "zero pose" and limits.clearance is None
    stated = freehex.replace(max_joint_angle=np.radians(40.0))
    assert pose_limits(stated).max_joint_angle == pytest.approx(40.0)
    assert pose_limits(stated, max_joint_angle=35.0).max_joint_angle == 35.0
    # the paper's sequence keeps to the default (it stays within 15-39 degrees)
    assert np.all(check_poses(freehex, paper_sequence(freehex)).ok)


def test_design_keeps_to_the_default_joint_angle_limit(freehex):
    design = design_poses(freehex, 20, "base", rng=3, candidates=800)
    limit = pose_limits(freehex).max_joint_angle
    assert check_poses(freehex, design.poses, max_joint_angle=90.0).joint_angles.max() <= limit
    # without the limit the same draw reaches far beyond it
    free = design_poses(freehex, 20, "base", rng=3, candidates=800, max_joint_angle=89.0)
    assert check_poses(freehex, free.poses, max_joint_angle=90.0).joint_angles.max() > limit + 10


def test_a_limit_below_the_zero_pose_s_own_angle_says_so(freehex):
    with pytest.raises(UsageError, match=r"joint-angle limit 20 deg is below the zero pose's own largest joint "
                                         r"angle \(32.5 deg, limb 3 at the base\)"):
        design_poses(freehex, 20, "base", rng=3, candidates=300, max_joint_angle=20.0)
    with pytest.raises(UsageError, match="geometry's max_joint_angle 25 deg is below"):
        design_poses(freehex.replace(max_joint_angle=np.radians(25.0)), 20, "base", candidates=300)
    with pytest.raises(UsageError, match=r"only \d+ of 300 candidate poses keep the limits .*joint angles <= 33 deg"):
        design_poses(freehex, 200, "base", rng=3, candidates=300, max_joint_angle=33.0)


def test_legs_keep_clear_of_each_other_where_the_geometry_states_a_diameter(freehex, rng):
    robot = freehex.replace(leg_diameter=40.0)
    poses = random_poses(robot.replace(strokes=None), 300, rng=rng, position_range=60.0, angle_range=0.6)
    check = check_poses(robot, poses, max_joint_angle=89.0)
    # the leg axes by hand, and their least distance by a dense search along both
    rotation = rotation_matrix(poses[:, 3:])
    tops = poses[:, None, :3] + np.einsum("nij,kj->nki", rotation, robot.platform_joints)
    fractions = np.linspace(0.0, 1.0, 201)[:, None]
    pairs = [(first, second) for first in range(6) for second in range(first + 1, 6)]
    for k in [*np.flatnonzero(check.colliding.any(axis=1))[:5].tolist(), 0]:
        for pair, (a, b) in enumerate(pairs):
            on_a = robot.base_joints[a] + fractions * (tops[k, a] - robot.base_joints[a])
            on_b = robot.base_joints[b] + fractions * (tops[k, b] - robot.base_joints[b])
            searched = np.linalg.norm(on_a[:, None] - on_b[None], axis=-1).min()
            assert check.leg_distances[k, pair] == pytest.approx(searched, abs=1.0)
    assert 0 < np.sum(check.colliding.any(axis=1)) < len(poses)
    assert not check_poses(robot, np.zeros((1, 6))).colliding.any()
    messages = check.problems(robot, [str(k) for k in range(len(poses))])
    assert any("apart (axis to axis; leg diameter 40)" in m for m in messages)
    design = design_poses(robot, 20, "base", rng=3, candidates=800)
    assert np.all(check_poses(robot, design.poses).ok)
    assert "leg axes at least 40 mm apart" in design.limits.describe("mm")
