"""A motion-capture calibration like issue 7's target, simulated: time, accuracy, later-session prediction.

Run: ``python benchmarks/bench_mocap.py [--repeats 5] [--seeds 5]``.

The robot: a 1 m-class hexapod (base radius 600 mm, platform 350 mm, height 800 mm, 300 mm strokes,
asymmetric), encoders in revolutions (about 70 mm per revolution, one scale per limb), a pose tracker
(motion capture) whose frame defines the base frame and whose rigid body defines the platform frame.
Noise: encoders 0.01 mm, tracker 0.1 mm per axis and 0.05 degree per axis. 108 random poses (+-60 mm,
+-8 degrees). Free: base, platform, offsets, scale = 18 + 18 + 6 + 6 = 48 parameters. The start
("nominal design"): every joint moved by up to 85 mm (about 50 mm rms per joint), offsets by up to
+-85 mm, scales by up to +-3 mm/rev.

Measured per seed:

* the wall time of ``hexcal.calibrate`` (ml) from the nominal design (median of ``--repeats``);
* a "careful least-squares fit" as baseline: the platform poses taken from the tracker readings as if
  exact, then ``scipy.optimize.least_squares`` (trf, analytic Jacobian, ``x_scale="jac"``) on the limb
  equations ``|h + R m_i - f_i| - o_i - scale_i l_i`` over the same 48 parameters;
* the rms error of both geometries' limb-length predictions on a later session (60 poses, the tracker
  set up 50 mm and ~17 degrees elsewhere), after registering the tracker frame to that session with
  :func:`hexcal.validate.validate` (``register=True``); the true geometry's figure for reference (the
  tracker noise alone).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import statistics
import time

import numpy as np
from scipy.optimize import least_squares

from hexcal.calibration import calibrate
from hexcal.geometry import Tracker, pack, unpack
from hexcal.measurements import Measurements
from hexcal.model.evaluation import column_map, evaluate
from hexcal.model.trackers import tracker_platform_poses
from hexcal.simulation import perturb, random_poses, simulate, symmetric_hexapod
from hexcal.validate import validate

FREE = ("base", "platform", "offsets", "scale")
NOISE = {"noise_encoder": 0.01, "noise_tracker": (0.1, np.radians(0.05))}
TARGET_SECONDS = 0.5


def robot(rng) -> object:
    """The true robot, encoders in revolutions, with its motion-capture tracker."""
    geometry = symmetric_hexapod(600.0, 350.0, 800.0, sensors=1, stroke=300.0, rng=7)
    scale = 70.0 + rng.uniform(-1.5, 1.5, 6)
    mocap = Tracker("mocap", "pose", np.zeros(6), [5.0, -12.0, 820.0, 0.02, -0.01, 0.5],
                    sigma=(0.1, np.radians(0.05)))
    return geometry.without_sensors(encoder_scale=scale, strokes=geometry.strokes / scale[:, None],
                                    trackers=(mocap,), encoder_sigma=0.01)


def poses(geometry, count, rng):
    return random_poses(geometry, count, rng=rng, position_range=60.0, angle_range=np.radians(8))


def least_squares_baseline(start, data):
    """Limb equations at the tracker-measured poses, fitted by scipy (the poses taken as exact)."""
    measured = tracker_platform_poses(start.trackers[0], data.trackers["mocap"])
    limbs = Measurements(encoders=data.encoders, sensors=np.zeros((data.count, 0)))  # tracker rows left out
    free = start.layout.indices(FREE)
    columns = column_map(start, free)

    def residuals(values):
        return evaluate(unpack(start, values, FREE), measured, limbs, jacobians=False).residuals[:, :6].ravel()

    def jacobian(values):
        evaluation = evaluate(unpack(start, values, FREE), measured, limbs, columns)
        return evaluation.parameter_jacobian[:, :6].reshape(-1, len(free))

    solution = least_squares(residuals, pack(start, FREE), jac=jacobian, x_scale="jac", method="trf",
                             xtol=1e-12, ftol=1e-12)
    return unpack(start, solution.x, FREE)


def one_seed(seed: int, repeats: int) -> dict:
    rng = np.random.default_rng(seed)
    truth = robot(rng)
    data = simulate(truth, poses(truth, 108, rng), rng=rng, **NOISE)
    start = perturb(perturb(truth, FREE[:3], 85.0, rng=rng), "scale", 3.0, rng=rng)
    joint_error = np.concatenate([start.base_joints - truth.base_joints, start.platform_joints - truth.platform_joints])
    walls = []
    for _ in range(repeats):
        began = time.perf_counter()
        result = calibrate(start, data, free=FREE)
        walls.append(time.perf_counter() - began)
    began = time.perf_counter()
    baseline = least_squares_baseline(start, data)
    baseline_seconds = time.perf_counter() - began
    moved = truth.replace(trackers=(dataclasses.replace(truth.trackers[0],
                                                        frame=np.array([40.0, -25.0, 20.0, 0.05, -0.03, 0.3])),))
    later = simulate(moved, poses(truth, 60, rng), rng=rng, **NOISE)

    def later_rms(geometry):
        return validate(geometry, later, register=True).limbs["mocap"]["all"]["rms"]

    return {"seed": seed, "start_rms_joint": float(np.sqrt(np.mean(np.sum(joint_error**2, axis=1)))),
            "converged": result.converged, "iterations": result.iterations, "seconds": statistics.median(walls),
            "ml_error": float(np.abs(pack(result.geometry, FREE[:3]) - pack(truth, FREE[:3])).max()),
            "ls_error": float(np.abs(pack(baseline, FREE[:3]) - pack(truth, FREE[:3])).max()),
            "ls_seconds": baseline_seconds, "later_ml": later_rms(result.geometry),
            "later_ls": later_rms(baseline), "later_truth": later_rms(truth)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seeds", type=int, default=5)
    args = parser.parse_args()
    logging.getLogger("hexcal").setLevel(logging.ERROR)
    header = ("seed", "start rms/joint mm", "conv", "iter", "ml s", "ml max err mm", "LS s", "LS max err mm",
              "later limbs rms: ml", "LS", "truth")
    print(" | ".join(header))
    rows = [one_seed(seed, args.repeats) for seed in range(args.seeds)]
    for r in rows:
        print(f"{r['seed']} | {r['start_rms_joint']:.1f} | {r['converged']} | {r['iterations']} | {r['seconds']:.3f} | "
              f"{r['ml_error']:.3g} | {r['ls_seconds']:.3f} | {r['ls_error']:.3g} | {r['later_ml']:.4f} | "
              f"{r['later_ls']:.4f} | {r['later_truth']:.4f}")
    slowest = max(r["seconds"] for r in rows)
    print(f"slowest ml calibration {slowest:.3f} s (target {TARGET_SECONDS} s): "
          f"{'met' if slowest < TARGET_SECONDS and all(r['converged'] for r in rows) else 'NOT met'}")


if __name__ == "__main__":
    main()
