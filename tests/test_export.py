"""hexcal export: LinuxCNC genhexkins HAL and flat JSON read back to the geometry they came from."""

import json

import numpy as np
import pytest

from hexcal import io
from hexcal.cli import main
from hexcal.errors import GeometryError
from hexcal.examples import example_geometry
from hexcal.export import flat_parameters, genhexkins_hal, geometry_from_flat, read_genhexkins_joints
from hexcal.geometry import Tracker, pack
from hexcal.kinematics import encoder_readings, leg_lengths
from hexcal.rotation import rotation_matrix
from hexcal.simulation import perturb, random_poses


@pytest.fixture(scope="module")
def calibrated():
    """A Free-Hex as a calibration leaves it: every joint and offset off by a full-precision amount,
    scaled encoders, a pose tracker (angles), a name."""
    rng = np.random.default_rng(11)
    geometry = perturb(perturb(example_geometry(), "base,platform", 0.5, rng=rng), "offsets", 0.2, rng=rng)
    tracker = Tracker(name="mocap", kind="pose", frame=np.array([900.0, -20.0, 5.0, 0.01, -0.02, 1.2]),
                      tool=np.array([0.0, 0.0, 250.0, 0.0, np.pi - 0.01, -0.7]))
    return geometry.replace(encoder_scale=1 + rng.normal(scale=1e-3, size=6), trackers=(tracker,),
                            name="Free-Hex calibrated")


def _rpy_matrix(roll, pitch, yaw):
    """posemath's pmRpyMatConvert, written out: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


def _rpy_from_matrix(matrix):
    pitch = np.arcsin(-matrix[2, 0])
    return np.arctan2(matrix[2, 1], matrix[2, 2]), pitch, np.arctan2(matrix[1, 0], matrix[0, 0])


def test_the_hal_file_sets_exactly_the_geometry_joints(calibrated):
    base, platform = read_genhexkins_joints(genhexkins_hal(calibrated, "made from a test"))
    assert np.array_equal(base, calibrated.base_joints)
    assert np.array_equal(platform, calibrated.platform_joints)


def test_genhexkins_inverse_kinematics_on_the_export_gives_hexcal_leg_lengths(calibrated):
    # the controller's model (genhexkins.c kinematicsInverse) on the exported joints, with the
    # orientation converted to roll-pitch-yaw, gives the strut lengths hexcal predicts
    base, platform = read_genhexkins_joints(genhexkins_hal(calibrated))
    poses = random_poses(calibrated, 20, rng=3)
    for pose in poses:
        rotation = _rpy_matrix(*_rpy_from_matrix(rotation_matrix(pose[3:])))
        struts = np.linalg.norm(pose[:3] + platform @ rotation.T - base, axis=1)
        np.testing.assert_allclose(struts, leg_lengths(calibrated, pose), rtol=0, atol=1e-9)


def test_the_hal_comments_give_home_offset_home_and_limits(calibrated):
    text = genhexkins_hal(calibrated)
    home = calibrated.offsets + calibrated.encoder_scale * encoder_readings(calibrated, np.zeros(6))
    for strut in range(6):
        [line] = [line for line in text.splitlines() if line.startswith(f"# strut {strut} ")]
        fields = dict(part.split(" = ") for part in line.split(": ", 1)[1].split("; ")[0].split(", "))
        assert float(fields[f"[JOINT_{strut}] HOME_OFFSET"]) == calibrated.offsets[strut]
        assert float(fields["HOME"]) == pytest.approx(home[strut], abs=1e-9)
        low, high = calibrated.offsets[strut] + calibrated.encoder_scale[strut] * calibrated.strokes[strut]
        assert (float(fields["MIN_LIMIT"]), float(fields["MAX_LIMIT"])) == (min(low, high), max(low, high))
        assert f"divided by {float(calibrated.encoder_scale[strut])!r}" in line


def test_a_hal_file_missing_a_coordinate_is_named(calibrated):
    text = genhexkins_hal(calibrated)
    cut = "\n".join(line for line in text.splitlines() if "platform.4.y" not in line)
    with pytest.raises(GeometryError, match=r"kinematics.hal: genhexkins.platform.4.y is not set"):
        read_genhexkins_joints(cut, "kinematics.hal")
    with pytest.raises(GeometryError, match=r"line \d+: genhexkins.base.0.x set twice"):
        read_genhexkins_joints(text + "setp genhexkins.base.0.x 1.0\n")


def test_the_flat_parameters_read_back_to_the_geometry(calibrated):
    flat = json.loads(json.dumps(flat_parameters(calibrated)))
    assert flat["units"] == "mm" and flat["angles"] == "degrees" and flat["name"] == "Free-Hex calibrated"
    assert flat["mocap.tool.beta"] == pytest.approx(180 - np.degrees(0.01))
    back = geometry_from_flat(flat, example_geometry().replace(trackers=calibrated.trackers))
    lengths = [k for k, name in enumerate(calibrated.layout.names) if not name.endswith(("alpha", "beta", "gamma"))]
    assert np.array_equal(pack(back)[lengths], pack(calibrated)[lengths])
    np.testing.assert_allclose(pack(back), pack(calibrated), rtol=1e-15, atol=1e-15)
    np.testing.assert_allclose([flat[f"limb{i}.length_at_zero_pose"] for i in range(1, 7)],
                               leg_lengths(calibrated, np.zeros(6)), rtol=0, atol=0)


def test_export_command_writes_both_formats_and_refuses_unknown_ones(tmp_path, calibrated, capsys):
    source = tmp_path / "calibrated.toml"
    io.save_geometry(calibrated, source)
    hal = tmp_path / "kinematics.hal"
    assert main(["export", str(source), "--format", "linuxcnc", "-o", str(hal)]) == 0
    base, _ = read_genhexkins_joints(hal.read_text())
    assert np.array_equal(base, io.load_geometry(source).base_joints)
    assert hal.read_text().startswith("# Exported by hexcal ")
    params = tmp_path / "params.json"
    assert main(["export", str(source), "-o", str(params)]) == 0  # the format from the suffix
    assert json.loads(params.read_text())["limb3.platform.z"] == calibrated.platform_joints[2, 2]
    capsys.readouterr()
    assert main(["export", str(source), "-o", str(tmp_path / "k.yaml")]) == 2
    assert "give --format (linuxcnc, json)" in capsys.readouterr().err
    assert main(["export", str(source), "--format", "json", "-o", str(source)]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["calibrated.toml", "kinematics.hal", "params.json"]
