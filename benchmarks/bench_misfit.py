"""Where the misfit threshold sits: wrong minima from far starts against good fits with unmodelled errors.

Run: ``python benchmarks/bench_misfit.py [--starts 20]``.

For every fit it prints the status, the largest ratio of a group's residual sigma to its reference
(the stated sigma, or the replicate scatter of an estimated group; ``MISFIT_RATIO`` in
:mod:`hexcal.calibration.variance` is the threshold), whether a second start reached the same minimum,
and the worst joint error against the truth.

* wrong minima: the Free-Hex, paper sequence, 1 µm noise (nothing stated: the replicates are the
  reference), 36 parameters from starts with every joint moved by up to 200 mm, and the coincident
  start (two base joints at one point);
* good fits with unmodelled errors: the same robot and sequence with joint play of 0.1-0.3 mm (each leg
  longer than its encoder says by ``play tanh(f / f_0)``, ``f`` its force under an off-axis payload:
  the same at both runs of a pose, so the replicates do not see it), from the paper's Table 2 start,
  nothing stated and 1 µm stated; and ``bench_real_like``'s robot (motion capture, encoders in
  revolutions, joint play and a tracker bias), nothing stated, true noise stated, 1 µm stated;
* a sensor of the wrong kind: 5 µm encoders and 2 µm ball-bars (the issue's noise), 25 mm missing
  from ball-bar 2 (a displacement sensor given as a distance) against the same data without it and
  with joint play of 0.3 mm, nothing stated, six draws: the largest zero statistic
  (:func:`hexcal.calibration.variance.missing_zeros`, standard deviations from no zero; the threshold
  is ``ZERO_SIGNIFICANCE``) and the sensor it names first.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import bench_real_like
from hexcal.calibration import calibrate, variance
from hexcal.calibration.variance import ZERO_SIGNIFICANCE
from hexcal.examples import example_geometry
from hexcal.model.evaluation import column_map, evaluate
from hexcal.model.frames import align_rigid
from hexcal.simulation import paper_sequence, perturb, simulate, with_joint_play

#: The Free-Hex's payload: off the axis (platform frame, mm) with a sideways pull.
FREEHEX_LOAD = {"centre": (40.0, -20.0, 260.0), "force": (0.4, 0.2, -1.0)}


def worst_ratio(result) -> float:
    """The largest group residual sigma over its reference (NaN without a reference)."""
    groups = {g["group"]: g for g in result.summary()["noise_groups"]}
    ratios = []
    for group in groups.values():
        reference = group["replicate"] if group["source"] == "estimated" else group["sigma"]
        estimate = group["estimate"]
        if reference and estimate is not None:
            ratios.append(estimate / reference)
    return max(ratios) if ratios else float("nan")


def joint_error(result, truth) -> float:
    expected = align_rigid(truth, result.geometry) if "start estimate" in result.frame else truth
    return float(np.max(np.abs(np.concatenate([result.geometry.base_joints - expected.base_joints,
                                               result.geometry.platform_joints - expected.platform_joints]))))


def row(label, result, truth) -> str:
    confirmed = "same minimum" if result.extra.get("minimum_confirmed") else ""
    return (f"{label} | {result.status} | {worst_ratio(result):.3g} | {confirmed} | {joint_error(result, truth):.3g} | "
            f"{result.seconds:.2f}")


def largest_zero(result, data) -> tuple[float, str]:
    """The largest zero statistic at the final fit (every sensor, no threshold) and its sensor."""
    indices = result.geometry.layout.indices(list(result.free))
    evaluation = evaluate(result.geometry, result.poses, data, column_map(result.geometry, indices))
    threshold, variance.ZERO_SIGNIFICANCE = variance.ZERO_SIGNIFICANCE, 0.0
    try:
        found = variance.missing_zeros(evaluation, np.where(evaluation.valid, 1.0 / result.sigmas, 0.0),
                                       result.geometry, indices)
    finally:
        variance.ZERO_SIGNIFICANCE = threshold
    return (abs(found[0][1]) / found[0][2], found[0][0]) if found else (0.0, "")


def zero_statistics(truth, start, draws: int = 6) -> None:
    print(f"\nsensor kinds (zero statistic threshold {ZERO_SIGNIFICANCE:g} std) | method | largest | sensor | named")
    for method in ("ml", "paper"):
        for seed in range(draws):
            data = simulate(truth, paper_sequence(truth), noise_encoder=0.005, noise_sensor=0.002, rng=seed)
            sensors = data.sensors.copy()
            sensors[:, 1] -= 25.0
            cases = {"correct": data, "joint play 0.3 mm": with_joint_play(truth, data, 0.3, **FREEHEX_LOAD),
                     "bb2 missing 25 mm": dataclasses.replace(data, sensors=sensors)}
            for label, readings in cases.items():
                result = calibrate(start, readings, free="base,platform", method=method)
                statistic, sensor = largest_zero(result, readings)
                print(f"seed {seed}, {label} | {method} | {statistic:.3g} | {sensor} | "
                      f"{'zero of its own' in result.message}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--starts", type=int, default=20)
    parser.add_argument("--seed", type=int, default=2024)
    args = parser.parse_args()
    logging.getLogger("hexcal").setLevel(logging.ERROR)
    truth, table2 = example_geometry("reference"), example_geometry("start")
    data = simulate(truth, paper_sequence(truth), noise_encoder=0.001, noise_sensor=0.001, rng=1)
    print("fit | status | largest residual / reference | second start | worst joint error (mm) | s")
    rng = np.random.default_rng(args.seed)
    starts = [perturb(truth, "base,platform", 200.0, rng) for _ in range(args.starts)]
    coincident = truth.replace(base_joints=np.vstack([truth.base_joints[1], truth.base_joints[1:]]))
    for k, start in enumerate([*starts, coincident]):
        label = f"far start {k + 1}" if k < len(starts) else "coincident start"
        print(row(label, calibrate(start, data, free="base,platform"), truth))
    for play in (0.1, 0.2, 0.3):
        played = with_joint_play(truth, data, play, **FREEHEX_LOAD)
        print(row(f"Free-Hex, play {play} mm, nothing stated", calibrate(table2, played, free="base,platform"),
                  truth))
        print(row(f"Free-Hex, play {play} mm, 1 µm stated",
                  calibrate(table2, played, free="base,platform", sigma_encoder=0.001, sigma_sensor=0.001), truth))
    zero_statistics(truth, table2)
    real_truth, start, first, _ = bench_real_like.case(0)
    for label, sigmas in bench_real_like.FITS.items():
        print(row(f"real-like, {label.split(', ', 1)[1]}", calibrate(start, first, free=bench_real_like.FREE,
                                                                    **sigmas), real_truth))


if __name__ == "__main__":
    main()
