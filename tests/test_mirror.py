"""The mirror twin of a distance-only set-up: same readings, other geometry; the start picks one."""

import numpy as np
import pytest

from hexcal import io
from hexcal.calibration import calibrate
from hexcal.calibration.mirror import describe_images, mirror_twin, nearer_twin
from hexcal.examples import example_geometry
from hexcal.geometry import pack, unpack
from hexcal.kinematics import encoder_readings, sensor_distances
from hexcal.model.frames import align_rigid
from hexcal.simulation import paper_sequence, perturb


@pytest.fixture(scope="module")
def poses(freehex):
    return paper_sequence(freehex)


@pytest.mark.parametrize("free", ["base,platform", "base,platform,sensors,targets",
                                  "base,platform,offsets,sensors,targets"])
def test_twin_reproduces_every_reading_with_another_geometry(freehex, poses, free):
    twin, twin_poses = mirror_twin(freehex, poses, free)
    np.testing.assert_allclose(encoder_readings(twin, twin_poses), encoder_readings(freehex, poses), atol=1e-9)
    np.testing.assert_allclose(sensor_distances(twin, twin_poses), sensor_distances(freehex, poses), atol=1e-9)
    assert np.abs(twin.base_joints - freehex.base_joints).max() > 10.0


def test_twin_keeps_the_fixed_parameters(freehex, poses):
    twin, _ = mirror_twin(freehex, poses, "base,platform")
    np.testing.assert_allclose(twin.sensor_base_points, freehex.sensor_base_points, atol=1e-12)
    np.testing.assert_allclose(twin.sensor_platform_points, freehex.sensor_platform_points, atol=1e-12)
    np.testing.assert_array_equal(twin.offsets, freehex.offsets)


def test_no_twin_when_fixed_points_span_space(freehex, poses):
    # the base joints are fixed and not coplanar (their heights differ): no reflection keeps them
    assert mirror_twin(freehex, poses, "platform") is None


def test_nearer_twin_returns_the_image_on_the_start_side(freehex, poses):
    twin, twin_poses = mirror_twin(freehex, poses, "base,platform")
    start = perturb(freehex, "base,platform", 5.0, rng=3)
    chosen, chosen_poses, images = nearer_twin(start, twin, twin_poses, "base,platform")
    assert images["flipped"]
    np.testing.assert_allclose(chosen.base_joints, freehex.base_joints, atol=1e-9)
    np.testing.assert_allclose(chosen_poses, poses, atol=1e-9)
    # its account of the two images is describe_images' of the one it returns
    described = describe_images(chosen, chosen_poses, "base,platform", flipped=True)
    assert images["note"] == described["note"]
    for key in ("platform_height", "mirror_platform_height", "targets_height", "mirror_targets_height"):
        assert images[key] == pytest.approx(described[key], abs=1e-9)
    _, _, again = nearer_twin(start, freehex, poses, "base,platform")
    assert not again["flipped"] and again == describe_images(freehex, poses, "base,platform")
    assert nearer_twin(start, freehex, poses, "platform")[2] is None


def test_a_start_about_as_far_from_both_images_keeps_the_solvers(freehex, poses):
    # a start 45% of the way from the truth to its twin is 34 and 41 mm (rms) from them: not clearly
    # nearer either (CLEARLY_NEARER), so whichever image the solver reached is kept; at 30% it is
    twin, twin_poses = mirror_twin(freehex, poses, "base,platform")
    for share, flips in ((0.45, (False, False)), (0.55, (False, False)), (0.3, (True, False)), (0.7, (False, True))):
        start = unpack(freehex, (1 - share) * pack(freehex) + share * pack(twin))
        for (reached, reached_poses, other), flipped in zip(((twin, twin_poses, freehex), (freehex, poses, twin)),
                                                            flips, strict=True):
            chosen, _, images = nearer_twin(start, reached, reached_poses, "base,platform")
            assert images["flipped"] == flipped, share
            np.testing.assert_allclose(chosen.base_joints, (other if flipped else reached).base_joints, atol=1e-9)


def test_describe_images_tells_them_apart_by_where_the_platform_is(freehex, poses):
    images = describe_images(freehex, poses, "base,platform")
    # the Free-Hex's platform joints sit 184 mm over its base joints, its targets 12.7 mm under them
    heights = np.mean(freehex.platform_joints[:, 2]) - np.mean(freehex.base_joints[:, 2])
    assert images["platform_height"] == pytest.approx(heights + np.mean(poses[:, 2]), abs=1.0)
    assert images["mirror_platform_height"] == pytest.approx(-images["platform_height"], rel=1e-9)
    assert images["targets_height"] < 0 < images["mirror_targets_height"]
    assert not images["warning"] and not images["flipped"]
    twin, twin_poses = mirror_twin(freehex, poses, "base,platform")
    reverse = describe_images(twin, twin_poses, "base,platform", flipped=True)
    assert reverse["warning"] and reverse["flipped"]
    assert "183.8 mm below the base joints' plane" in reverse["note"] and "this is the wrong image" in reverse["note"]
    assert describe_images(freehex, poses, "platform") is None


@pytest.fixture(scope="module")
def mirror_side_start(freehex_start):
    """The paper's Table 2 start reflected through the targets' plane: the platform below the base."""
    start, _ = mirror_twin(freehex_start, np.zeros((1, 6)), "base,platform")
    return start


def test_a_start_on_the_mirror_side_ends_at_the_mirror_image_and_says_so(freehex, freehex_paper_data, mirror_side_start,
                                                                         caplog):
    result = calibrate(mirror_side_start, freehex_paper_data, free="base,platform")
    assert result.converged
    twin, _ = mirror_twin(freehex, freehex_paper_data.true_poses, "base,platform")
    np.testing.assert_allclose(result.geometry.base_joints, align_rigid(twin, result.geometry, base=True,
                                                                        platform=False).base_joints, atol=1e-6)
    images = result.summary()["mirror"]
    assert images["warning"] and images["platform_height"] < -150.0 < 150.0 < images["mirror_platform_height"]
    assert "warning: mirror image" in result.message and "wrong image" in result.message
    assert any("wrong image" in record.getMessage() for record in caplog.records)


def test_the_command_line_and_the_report_name_the_mirror_image(tmp_path, freehex_paper_data, mirror_side_start, capsys):
    from hexcal.cli import main

    data_file, start_file = tmp_path / "data.csv", tmp_path / "mirror_start.toml"
    io.save_measurements(freehex_paper_data, mirror_side_start, data_file)
    io.save_geometry(mirror_side_start, start_file)
    report = tmp_path / "report.html"
    assert main(["calibrate", str(start_file), str(data_file), "--free", "base,platform",
                 "-o", str(tmp_path / "c.toml"), "--report", str(report)]) == 0
    printed = capsys.readouterr().out
    assert "warning: mirror image" in printed and "mm below the base joints' plane" in printed
    page = report.read_text()
    assert "<h2>Mirror image</h2>" in page and "this is the wrong image" in page
    # a start on the right side: one line says there is an image and where its platform would be
    io.save_geometry(example_geometry("start"), start_file)
    assert main(["calibrate", str(start_file), str(data_file), "--free", "base,platform",
                 "-o", str(tmp_path / "c.toml")]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if "mirror image" in line]
    assert len(lines) == 1 and lines[0].startswith("mirror image:") and "mm above the base joints' plane" in lines[0]
