"""Several layouts of a reconfigurable hexapod in one calibration: per-session groups of any kind.

The Free-Hex's feet are put down elsewhere for each layout (:func:`hexcal.simulation.move_feet`); the
platform, legs and ball-bars stay. The sessions are calibrated together with ``per_session=("base",)``.
"""

import functools
import logging

import numpy as np
import pytest

from hexcal import calibrate
from hexcal.errors import GeometryError, UsageError
from hexcal.examples import example_geometry
from hexcal.geometry import pack, unpack
from hexcal.model.evaluation import column_map, evaluate, stack_sessions
from hexcal.model.frames import rigid_fit
from hexcal.model.sessions import SessionGeometry
from hexcal.model.setup import ProblemSetup
from hexcal.simulation import move_feet, paper_sequence, perturb, random_poses, simulate

SIGMA = 0.001  # mm


@functools.cache
def layouts(count=3, distance=25.0, seed=3):
    """``count`` layouts of the Free-Hex: the truth of each (the first as built)."""
    truth = example_geometry("reference")
    rng = np.random.default_rng(seed)
    return (truth, *(move_feet(truth, distance, rng) for _ in range(count - 1)))


def starts_for(truths, rng, magnitude=2.0):
    """Each layout's rough start: the paper's Table 2 platform, its feet measured to ``magnitude`` mm."""
    table2 = example_geometry("start")
    return [perturb(table2.replace(base_joints=t.base_joints), "base", magnitude, rng=rng) for t in truths]


def two_sensors(geometry):
    """``geometry`` without its third ball-bar."""
    return geometry.replace(sensor_names=geometry.sensor_names[:2],
                            sensor_platform_points=geometry.sensor_platform_points[:2],
                            sensor_base_points=geometry.sensor_base_points[:2], sensor_sigmas=None,
                            sensor_kinds=None, sensor_zeros=None)


def paper_data(truths, noise=0.0, rng=None):
    return [simulate(t, paper_sequence(t), noise_encoder=noise, noise_sensor=noise, rng=rng) for t in truths]


@pytest.fixture(autouse=True)
def quiet():
    """The paper sequence repeats its poses (a warning per session)."""
    logger = logging.getLogger("hexcal")
    level = logger.level
    logger.setLevel(logging.ERROR)
    yield
    logger.setLevel(level)


def test_three_layouts_noise_free_every_joint_recovered(rng):
    truths = layouts()
    result = calibrate(starts_for(truths, rng), paper_data(truths), free="base,platform", per_session="base",
                       sigma_encoder=SIGMA, sigma_sensor=SIGMA)
    assert result.converged, result.message
    assert len(result.parameter_names) == 3 * 18 + 18 == result.rank  # the fixed targets fix every base frame
    assert "limb6.base.z~3" in result.parameter_names and "limb6.platform.z~2" not in result.parameter_names
    assert len(result.session_geometries) == 3 and result.geometry is result.session_geometries[0]
    for found, truth in zip(result.session_geometries, truths, strict=True):
        assert np.abs(found.base_joints - truth.base_joints).max() < 1e-6
        assert np.abs(found.platform_joints - truth.platform_joints).max() < 1e-6
    summary = result.summary()
    assert summary["per_session"] == ["base"] and summary["sessions"] == 3
    assert [layout["poses"] for layout in summary["layouts"]] == [241] * 3
    third = summary["layouts"][2]
    assert third["parameters"]["limb2.base.y~3"] == pytest.approx(truths[2].base_joints[1, 1], abs=1e-6)
    assert third["std"]["limb2.base.y~3"] == summary["std"]["limb2.base.y~3"] > 0
    assert third["rms_residual"] < 1e-9


def aligned_error(found, truth):
    """Largest joint error of a base frame the data cannot see, after the best rigid fit."""
    rotation, translation = rigid_fit(found, truth)
    return np.abs(found @ rotation.T + translation - truth).max()


def test_layouts_own_base_frames_with_the_start_convention(rng):
    """``frame="start"``: each layout's own base frame fitted to its own start; nothing left undetermined."""
    truths = layouts()
    free = "base,platform,sensors,targets"
    start = [perturb(t, free, 0.5, rng=rng) for t in truths]
    data = [simulate(t, random_poses(t, 60, rng=rng)) for t in truths]
    options = dict(free=free, per_session="base,targets", sigma_encoder=SIGMA, sigma_sensor=SIGMA)
    fitted = calibrate(start, data, frame="start", **options)
    paper = calibrate(start, data, **options)
    assert fitted.converged and not fitted.undetermined and not fitted.held
    assert len(fitted.parameter_names) - fitted.rank == 24
    for found, begun in zip(fitted.session_geometries, start, strict=True):  # each near its own start
        assert aligned_error(found.base_joints, begun.base_joints) == pytest.approx(
            np.abs(found.base_joints - begun.base_joints).max(), rel=0.5)
    # the frame-independent quantities do not depend on the convention: a foot-to-foot distance
    for found, other in zip(fitted.session_geometries, paper.session_geometries, strict=True):
        assert np.linalg.norm(found.base_joints[4] - found.base_joints[1]) == pytest.approx(
            np.linalg.norm(other.base_joints[4] - other.base_joints[1]), abs=1e-6)
    assert np.all(np.isfinite(fitted.std)) and fitted.std_by_name()["limb1.base.x~3"] > 0


@pytest.mark.parametrize("per_session, invisible", [("base,targets", 6 * 3 + 6), ("base", 6 + 6)])
def test_layouts_own_base_frames_are_fixed_each_by_the_convention(rng, per_session, invisible):
    """Every base-frame quantity per session: each layout's base frame is invisible on its own (6 each).

    With the targets shared, one rigid motion of every layout's base together is (6), fixed by the first.
    """
    truths = layouts()
    free = "base,platform,sensors,targets"
    start = [perturb(t, free, 0.5, rng=rng) for t in truths]
    result = calibrate(start, [simulate(t, random_poses(t, 60, rng=rng)) for t in truths], free=free,
                       per_session=per_session, sigma_encoder=SIGMA, sigma_sensor=SIGMA)
    assert result.converged, result.message
    assert len(result.parameter_names) - result.rank == invisible == len(result.held)
    assert not result.undetermined
    own = per_session == "base,targets"
    assert ("limb1.base.x~3" in result.held) == own and ("each layout's base frame" in result.frame) == own
    for name in result.held:
        assert pack(result.expanded)[result.expanded.layout.index(name)] == pytest.approx(0.0, abs=1e-9)
        assert result.std_by_name()[name] == 0.0
    for found, truth in zip(result.session_geometries, truths, strict=True):
        assert aligned_error(found.base_joints, truth.base_joints) < 1e-6
        assert aligned_error(found.platform_joints, truth.platform_joints) < 1e-6
        assert found.base_joints[0] == pytest.approx(np.zeros(3), abs=1e-9) or not own
    if not own:  # one motion for all: the layouts keep their relative placement
        first, third = result.session_geometries[0], result.session_geometries[2]
        rotation, translation = rigid_fit(first.base_joints, truths[0].base_joints)
        assert np.abs(third.base_joints @ rotation.T + translation - truths[2].base_joints).max() < 1e-6


def test_session_jacobian_matches_finite_differences(rng):
    truths = layouts()
    geometry = SessionGeometry.from_sessions(truths, ("base", "offsets"))
    data = [simulate(t, random_poses(t, 5, rng=rng), noise_sensor=0.01, rng=rng) for t in truths]
    stacked, session = stack_sessions(data)
    poses = np.concatenate([d.true_poses for d in data])
    free = geometry.layout.indices(["base", "platform", "offsets"])
    evaluation = evaluate(geometry, poses, stacked, column_map(geometry, free), session=session)
    assert evaluation.parameters.groups is not None
    analytic = evaluation.parameter_jacobian
    values, step = pack(geometry), 1e-6
    for column, index in enumerate(free):
        moved = []
        for sign in (1.0, -1.0):
            shifted = values.copy()
            shifted[index] += sign * step
            moved.append(evaluate(unpack(geometry, shifted), poses, stacked, jacobians=False,
                                  session=session).residuals)
        numeric = (moved[0] - moved[1]) / (2 * step)
        assert np.abs(numeric - analytic[:, :, column]).max() < 1e-6, geometry.layout.names[index]
    # the products over the session groups equal those of the dense Jacobian
    dense = analytic.reshape(-1, len(free))
    assert np.allclose(evaluation.parameters.normal(), dense.T @ dense, atol=1e-9)
    matrices = rng.normal(size=(len(poses), 6, analytic.shape[1]))
    expected = sum((m @ a).T @ (m @ a) for m, a in zip(matrices, analytic, strict=True))
    assert np.allclose(evaluation.parameters.left_gram(matrices), expected, atol=1e-9)


def test_session_geometry_round_trips(rng):
    truths = layouts()
    geometry = SessionGeometry.from_sessions(truths, ("base",))
    assert [np.array_equal(g.base_joints, t.base_joints) for g, t in zip(geometry.split(), truths, strict=True)] \
        == [True] * 3
    values = pack(geometry) + rng.normal(size=len(geometry.layout))
    again = unpack(geometry, values)
    assert np.array_equal(pack(again), values) and isinstance(again, SessionGeometry)
    assert np.array_equal(again.session_geometry(2).platform_joints, again.platform_joints)


def test_one_layout_alone_and_together_the_platform_sigma(rng):
    """At 1 µm the three layouts' shared platform joints are better known than from one layout alone."""
    truths = layouts()
    data = paper_data(truths, SIGMA, rng)
    starts = starts_for(truths, rng)
    options = dict(free="base,platform", sigma_encoder=SIGMA, sigma_sensor=SIGMA)
    alone = calibrate(starts[0], data[0], **options)
    together = calibrate(starts, data, per_session="base", **options)
    platform = [n for n in alone.parameter_names if ".platform." in n]
    ratio = (np.array([together.std_by_name()[n] for n in platform])
             / np.array([alone.std_by_name()[n] for n in platform]))
    # 1/sqrt(3) = 0.58 for three repeats of one layout; three different layouts see the platform in
    # complementary ways and do better (0.21-0.36 here)
    assert np.all(ratio <= 0.75)
    # SPEC: result.std names a shared parameter as before and a per-session one with its session
    by_name = together.std_by_name()
    assert together.std["limb1.platform.x"] == by_name["limb1.platform.x"]
    assert together.std["limb1.base.x~2"] == by_name["limb1.base.x~2"] > 0
    assert "limb1.base.x~3" in together.std and "limb1.base.x~4" not in together.std
    assert dict(together.std) == {n: together.std[k] for k, n in enumerate(together.parameter_names)}
    with pytest.raises(KeyError, match=r"limb1\.base\.x~4"):
        together.std["limb1.base.x~4"]


def test_monte_carlo_errors_agree_with_the_reported_sigma():
    """Normalised errors of every layout's joints, 20 noise draws of three layouts: standard deviation ~1."""
    truths = layouts()
    rng = np.random.default_rng(11)
    starts = starts_for(truths, rng)
    truth_values = SessionGeometry.from_sessions(truths, ("base",))
    normalized = []
    for _ in range(20):
        result = calibrate(starts, paper_data(truths, SIGMA, rng), free="base,platform", per_session="base",
                           sigma_encoder=SIGMA, sigma_sensor=SIGMA)
        assert result.converged
        true = pack(truth_values)[[truth_values.layout.index(n) for n in result.parameter_names]]
        normalized.append((result.parameters - true) / result.std)
    spread = float(np.std(np.concatenate(normalized)))
    assert 0.8 < spread < 1.2


def test_bad_layouts(rng, caplog):
    truths = layouts()
    data = [simulate(t, random_poses(t, 20, rng=rng)) for t in truths[:2]]
    starts = list(truths[:2])
    with pytest.raises(UsageError, match="'base' must also be free"):
        calibrate(starts, data, free="platform", per_session="base")
    with pytest.raises(UsageError, match="3 start geometries for 2 data sets"):
        calibrate(list(truths), data, free="base", per_session="base")
    fewer = two_sensors(starts[1])
    with pytest.raises(GeometryError, match="start 2: sensors bb1, bb2, but start 1 has bb1, bb2, bb3"):
        calibrate([starts[0], fewer], data, free="base", per_session="base")
    other_platform = starts[1].replace(platform_joints=starts[1].platform_joints + 0.5)
    with caplog.at_level(logging.WARNING, logger="hexcal"):
        result = calibrate([starts[0], other_platform], data, free="base,platform", per_session="base",
                           sigma_encoder=SIGMA, sigma_sensor=SIGMA)
    assert "start 2 differs from start 1" in caplog.text and "the values of start 1 are used" in caplog.text
    assert result.converged and np.abs(result.session_geometries[1].base_joints - truths[1].base_joints).max() < 1e-6
    with pytest.raises(UsageError, match="paper method"):
        calibrate(starts, data, free="base", per_session="base", method="paper")


def test_the_setup_of_layouts_frees_every_sessions_copies():
    """The free set over three layouts, against the expanded layout built by hand; one session drops per_session."""
    truths = list(layouts())
    setup = ProblemSetup.of(truths, 3, "base,platform,targets", fix="limb2.platform.z", per_session="base,targets")
    by_hand = SessionGeometry.from_sessions(truths, ("base", "targets")).layout
    assert setup.names == tuple(n for n, g in zip(by_hand.names, by_hand.groups, strict=True)
                                if g in ("base", "platform", "targets") and n != "limb2.platform.z")
    assert setup.groups == ("base", "targets") and setup.per_session == ("base", "targets")
    assert setup.fix.base_free and setup.fix.base_per_session and not setup.fix.platform_free
    assert "limb1.base.x~3" in setup.fix.held and setup.prior() is None
    single = ProblemSetup.of(truths[:1], 1, "base", per_session="base")
    assert single.per_session == () and single.work is truths[0] and not single.several_layouts
    with pytest.raises(UsageError, match="'base' must also be free"):
        ProblemSetup.of(truths[:1], 1, "platform", per_session="base")  # checked even with one session


def test_calibrate_command_with_two_layouts(rng, tmp_path, capsys):
    from hexcal.cli import main
    from hexcal.io import load_geometry, save_geometry, save_measurements

    truths = layouts()[:2]
    paths = []
    for k, (truth, start) in enumerate(zip(truths, starts_for(truths, rng), strict=True)):
        geometry, data = tmp_path / f"start{k}.toml", tmp_path / f"layout{k}.csv"
        save_geometry(start, geometry)
        save_measurements(simulate(truth, random_poses(truth, 60, rng=rng)), truth, data)
        paths += [str(geometry), str(data)]
    outputs = [tmp_path / "cal0.toml", tmp_path / "cal1.toml"]
    summary = tmp_path / "summary.json"
    arguments = ["calibrate", *paths, "--free", "base,platform", "--per-session", "base", "--summary", str(summary),
                 "--sigma-encoder", "0.001", "--sigma-sensor", "0.001"]
    assert main([*arguments, "-o", str(outputs[0])]) == 2
    assert "2 geometry file(s) but 1 -o output(s)" in capsys.readouterr().err
    assert not summary.exists() and not outputs[0].exists()
    assert main(["calibrate", *paths, str(tmp_path / "start0.toml"), "--free", "base", "-o", "a.toml", "-o",
                 "b.toml", "-o", "c.toml"]) == 2
    assert "a geometry file with no data file after it" in capsys.readouterr().err
    assert main([*arguments, "--per-session", "sensors", "-o", str(outputs[0]), "-o", str(outputs[1])]) == 2
    assert "'sensors' must also be free" in capsys.readouterr().err
    assert main([*arguments, "-o", str(outputs[0]), "-o", str(outputs[1])]) == 0
    printed = capsys.readouterr().out
    assert "session 2 (" in printed and "layout1.csv" in printed
    for output, truth in zip(outputs, truths, strict=True):
        assert np.abs(load_geometry(output).base_joints - truth.base_joints).max() < 1e-6
    import json

    layouts_summary = json.loads(summary.read_text())["layouts"]
    assert [layout["source"].endswith(f"layout{k}.csv") for k, layout in enumerate(layouts_summary)] == [True] * 2


def test_analyze_predicts_the_joint_fit(rng):
    """The analysis of several layouts at their poses gives the σ the joint calibration reports."""
    from hexcal.analysis import analyze

    truths = layouts()
    free = "base,platform,sensors,targets"
    pose_sets = [random_poses(t, 40, rng=rng) for t in truths]
    data = [simulate(t, p) for t, p in zip(truths, pose_sets, strict=True)]
    options = dict(sigma_encoder=SIGMA, sigma_sensor=SIGMA)
    analysis = analyze(list(truths), pose_sets, free, per_session="base,targets", **options)
    result = calibrate(list(truths), data, free=free, per_session="base,targets", **options)
    assert analysis.parameters == result.parameter_names and analysis.identifiable == result.rank == 108 - 24
    predicted, reported = analysis.std_by_name(), result.std_by_name()
    assert all(predicted[n] == pytest.approx(reported[n], rel=1e-4, abs=1e-12) for n in reported)
    labels = [entry["label"] for entry in analysis.unidentifiable]
    assert len(labels) == 24 and "layout 3 base frame rotation about z" in labels
    assert "platform frame translation along x" in labels and "24 rigid motions" in analysis.verdict()
    assert "limb2.base~3" in analysis.joints
    # what one layout alone predicts for the shared platform: worse
    alone = analyze(truths[0], pose_sets[0], free, **options)
    assert alone.joints["limb4.platform"] > analysis.joints["limb4.platform"] > 0


def test_analyze_command_with_layouts(rng, tmp_path, capsys):
    import json

    from hexcal.cli import main
    from hexcal.io import save_geometry, save_measurements

    truths = layouts()[:2]
    paths = []
    for k, truth in enumerate(truths):
        geometry, data = tmp_path / f"layout{k}.toml", tmp_path / f"layout{k}.csv"
        save_geometry(truth, geometry)
        save_measurements(simulate(truth, random_poses(truth, 30, rng=rng)), truth, data)
        paths += [str(geometry), str(data)]
    output = tmp_path / "analysis.json"
    assert main(["analyze", *paths, "--free", "base,platform", "--per-session", "base", "--sigma-encoder", "0.001",
                 "--sigma-sensor", "0.001", "--json", str(output)]) == 0
    analysis = json.loads(output.read_text())
    assert analysis["identifiable"] == 54 and "limb1.base.x~2" in analysis["std"] and analysis["poses"] == 60
    assert "54 of 54 identifiable" in capsys.readouterr().out


def test_designed_recalibration_after_a_move_reaches_the_papers_sigma():
    """The new feet, the platform known: a fifth of the paper's 241 poses reaches its feet-only σ, and the
    realised errors of calibrations at the designed poses agree with the predicted σ."""
    from hexcal.analysis import analyze
    from hexcal.design import design_for_target, design_poses

    moved = layouts()[1]
    paper = analyze(moved, paper_sequence(moved), "base", SIGMA, SIGMA)
    options = dict(rng=5, candidates=600)
    design = design_for_target(moved, paper.worst_joint[1], "base", SIGMA, SIGMA, **options)
    assert len(design.poses) <= 241 // 5 and design.analysis.worst_joint[1] <= paper.worst_joint[1]
    tighter = design_for_target(moved, paper.worst_joint[1] / 4, "base", SIGMA, SIGMA, **options)
    assert tighter.analysis.worst_joint[1] <= paper.worst_joint[1] / 4 < design.analysis.worst_joint[1]
    fewer = design_poses(moved, len(tighter.poses) - 1, "base", SIGMA, SIGMA, **options)
    assert fewer.analysis.worst_joint[1] > paper.worst_joint[1] / 4  # the smallest designed set
    rng = np.random.default_rng(8)
    start = perturb(moved, "base", 2.0, rng=rng)
    normalized = []
    for _ in range(20):
        data = simulate(moved, design.poses, noise_encoder=SIGMA, noise_sensor=SIGMA, rng=rng)
        result = calibrate(start, data, free="base", sigma_encoder=SIGMA, sigma_sensor=SIGMA)
        assert result.converged
        normalized.append((result.parameters - pack(moved, "base")) / result.std)
    assert 0.7 < float(np.std(np.concatenate(normalized))) < 1.3


def test_design_command_target_std(tmp_path, capsys):
    from hexcal.cli import main
    from hexcal.io import load_measurements, save_geometry

    geometry = tmp_path / "moved.toml"
    save_geometry(layouts()[1], geometry)
    output = tmp_path / "poses.csv"
    arguments = ["design", str(geometry), "--free", "base", "--sigma-encoder", "0.001", "--sigma-sensor", "0.001",
                 "--seed", "2", "--candidates", "400", "-o", str(output)]
    assert main([*arguments, "--target-std", "0.01"]) == 0
    printed = capsys.readouterr().out
    count = len(load_measurements(output, layouts()[1]).encoders)
    assert f"reach the target std 0.01 mm: {count}," in printed
    assert main([*arguments, "--target-std", "1e-9"]) == 2
    assert "not reached" in capsys.readouterr().err
    assert main([*arguments, "--target-std", "0.01", "--count", "5"]) == 2


def test_calibrate_command_refuses_layouts_with_other_sensors(rng, tmp_path, capsys):
    from hexcal.cli import main
    from hexcal.io import save_geometry, save_measurements

    first, second = layouts()[:2]
    fewer = two_sensors(second)
    paths = []
    for name, geometry, truth in (("a", first, first), ("b", fewer, second)):
        save_geometry(geometry, tmp_path / f"{name}.toml")
        save_measurements(simulate(truth, random_poses(truth, 20, rng=rng)), truth, tmp_path / f"{name}.csv")
        paths += [str(tmp_path / f"{name}.toml"), str(tmp_path / f"{name}.csv")]
    outputs = [tmp_path / "a_cal.toml", tmp_path / "b_cal.toml"]
    assert main(["calibrate", *paths, "--free", "base", "--per-session", "base", "-o", str(outputs[0]),
                 "-o", str(outputs[1])]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "b.toml: sensors bb1, bb2, but" in error[0] and "a.toml has bb1, bb2, bb3" in error[0]
    assert not any(o.exists() for o in outputs)

