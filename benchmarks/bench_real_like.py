"""A simulated analogue of issue 11's real case: what nothing stated gives, against a careful fit.

Run: ``python benchmarks/bench_real_like.py [--seeds 4]``; ``--write DIR`` writes seed 0's files
(the shipped ``examples/reallike_*``: start geometry, calibration session, later session).

The robot: a 1 m-class hexapod (base radius 600 mm, platform 350 mm, height 800 mm), encoders read in
motor revolutions (about 70 mm per revolution, one scale per limb), its pose measured by motion capture
(a pose tracker whose frame defines the base frame). Noise: encoders 5 µm, tracker 0.05 mm and 0.02
degree per axis. On top, errors that are not white noise, a few tenths of a millimetre:

* joint play (:func:`hexcal.simulation.with_joint_play`): each leg is longer than its encoder says by
  ``0.15 mm tanh(f_i / f_0)``, ``f_i`` the leg's force under a payload (its centre of mass off the
  platform's axis, plus a sideways pull), so the sign follows the force direction and changes over the
  workspace;
* a tracker bias that varies smoothly over the tracker's volume (:func:`hexcal.simulation.with_tracker_bias`:
  0.12 mm, wavelength 400 mm per axis; 0.01 degree in orientation), fixed to the tracker: it moves with it.

Session 1: 108 random poses (+-60 mm, +-8 degrees). Session 2: 60 other poses, the tracker set up again
50 mm and 17 degrees elsewhere. Free: base, platform, offsets, scale (48 parameters); the start: every
joint moved by up to 5 mm, offsets by 5 mm, scales by 0.3 mm/rev (a drawing and a datasheet).

Compared on session 2 (``hexcal validate --register``: the tracker frame fitted to session 2, then
the rms of the limb lengths at the measured poses): hexcal with nothing stated (the default: sigmas
estimated), hexcal given the true white-noise sigmas, hexcal with the old 1 µm default, and plain least
squares on the limb residuals at the tracker-measured poses (what users of such robots run).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import statistics
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from bench_mocap import least_squares_baseline
from hexcal import io
from hexcal.calibration import calibrate
from hexcal.geometry import LIMBS, Tracker, pack
from hexcal.simulation import (
    perturb,
    random_poses,
    simulate,
    symmetric_hexapod,
    with_joint_play,
    with_tracker_bias,
)
from hexcal.validate import validate

FREE = ("base", "platform", "offsets", "scale")
ENCODER_SIGMA = 0.005
TRACKER_SIGMA = (0.05, float(np.radians(0.02)))
PLAY = 0.15                      # mm
BIAS = 0.12                      # mm
BIAS_ANGLE = float(np.radians(0.01))
WAVELENGTH = 400.0               # mm
SECOND_FRAME = np.array([40.0, -25.0, 20.0, 0.05, -0.03, 0.3])


def robot(rng) -> object:
    """The true robot: encoders in revolutions, a motion-capture tracker, nothing stated about noise."""
    geometry = symmetric_hexapod(600.0, 350.0, 800.0, sensors=1, stroke=300.0, rng=7)
    scale = 70.0 + rng.uniform(-1.5, 1.5, LIMBS)
    mocap = Tracker("mocap", "pose", np.zeros(6), [5.0, -12.0, 820.0, 0.02, -0.01, 0.5])
    return geometry.replace(sensor_names=(), sensor_platform_points=np.zeros((0, 3)),
                            sensor_base_points=np.zeros((0, 3)), sensor_sigmas=None, encoder_scale=scale,
                            strokes=geometry.strokes / scale[:, None], trackers=(mocap,),
                            name="real-like hexapod (simulated): encoders in revolutions, motion capture")


LOAD = {"centre": (120.0, -60.0, 900.0), "force": (0.4, 0.2, -1.0)}  # off the axis, and a sideways pull


def session(truth, poses, rng, frame=None):
    """Readings with white noise, joint play and a smooth tracker bias (the tracker at ``frame``)."""
    tracker = truth.trackers[0] if frame is None else dataclasses.replace(truth.trackers[0], frame=frame)
    robot_now = truth.replace(trackers=(tracker,))
    data = simulate(robot_now, poses, noise_encoder=ENCODER_SIGMA, noise_tracker=TRACKER_SIGMA, rng=rng)
    data = with_joint_play(truth, data, PLAY, **LOAD)
    return with_tracker_bias(data, "mocap", BIAS, WAVELENGTH, BIAS_ANGLE)


def case(seed: int):
    """The truth, the start estimate and the two sessions of one seed."""
    rng = np.random.default_rng(seed)
    truth = robot(rng)
    first = session(truth, poses(truth, 108, rng), rng)
    second = session(truth, poses(truth, 60, rng), rng, frame=SECOND_FRAME)
    start = perturb(perturb(truth, FREE[:3], 5.0, rng=rng), "scale", 0.3, rng=rng)
    return truth, start, first, second


def poses(geometry, count, rng):
    return random_poses(geometry, count, rng=rng, position_range=60.0, angle_range=np.radians(8))


FITS = {
    "hexcal, nothing stated": {},
    "hexcal, true noise stated": {"sigma_encoder": ENCODER_SIGMA, "sigma_tracker": TRACKER_SIGMA},
    "hexcal, old 1 µm default": {"sigma_encoder": 0.001, "sigma_tracker": (0.001, float(np.radians(0.01)))},
}


def one_seed(seed: int) -> dict:
    truth, start, first, second = case(seed)
    geometries = {}
    for label, sigmas in FITS.items():
        result = calibrate(start, first, free=FREE, **sigmas)
        geometries[label] = result.geometry
        if label == "hexcal, nothing stated":
            estimated = result.summary()["estimated_sigmas"]
            status = result.status
    geometries["plain least squares (limbs at tracker poses)"] = least_squares_baseline(start, first)
    row = {"seed": seed, "status": status, "estimated": estimated}
    for label, geometry in geometries.items():
        row[label] = validate(geometry, second, register=True).limbs["mocap"]["all"]["rms"]
        row[label + " joint"] = float(np.max(np.abs(pack(geometry, FREE[:2]) - pack(truth, FREE[:2]))))
    row["truth"] = validate(truth, second, register=True).limbs["mocap"]["all"]["rms"]
    return row


def write_example(directory: Path) -> None:
    truth, start, first, second = case(0)
    directory.mkdir(parents=True, exist_ok=True)
    io.save_geometry(start, directory / "reallike_start.toml",
                     header="Start estimate of the simulated real-like hexapod (benchmarks/bench_real_like.py, "
                            "seed 0): joints off by up to 5 mm; no noise stated")
    io.save_measurements(first, start, directory / "reallike_session1.csv")
    io.save_measurements(second, start, directory / "reallike_session2.csv")
    io.save_geometry(truth, directory / "reallike_truth.toml", header="The simulated truth (seed 0)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--write", type=Path, metavar="DIR", help="write seed 0's files there and stop")
    args = parser.parse_args()
    logging.getLogger("hexcal").setLevel(logging.ERROR)
    if args.write:
        write_example(args.write)
        return
    rows = [one_seed(seed) for seed in range(args.seeds)]
    labels = [*FITS, "plain least squares (limbs at tracker poses)"]
    for row in rows:
        print(f"seed {row['seed']}: {row['status']}, estimated {row['estimated']}; later-session limb rms (mm): "
              + ", ".join(f"{label} {row[label]:.4f}" for label in labels) + f", truth {row['truth']:.4f}")
    print("\nmedian over seeds | later-session limb rms (mm) | worst joint error (mm)")
    for label in labels:
        print(f"{label} | {statistics.median(r[label] for r in rows):.4f} | "
              f"{statistics.median(r[label + ' joint'] for r in rows):.3f}")
    print(f"the truth | {statistics.median(r['truth'] for r in rows):.4f} | 0")


if __name__ == "__main__":
    main()
