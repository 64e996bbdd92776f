"""Where to put the cross-validation warning: held-out over in-sample rms in three kinds of case.

Run: ``python benchmarks/bench_cross_validation.py [--seeds 4] [--folds 5]``. On the Free-Hex, from its
paper's Table 2 start, 5-fold cross-validation (:func:`hexcal.crossval.cross_validate`) of

* **noise only**: the paper's 241 poses, 1 µm on encoders and ball-bars, 36 and 54 parameters;
* **unmodelled errors**: the same with joint play (20 µm, following the leg forces under the platform's
  weight, :func:`hexcal.simulation.with_joint_play`), a lead-screw error on every encoder (5 µm, 4 mm
  period, its own phase per limb) and a quadratic non-linearity of the ball-bars (3 µm at 10 mm
  from mid-range);
* **over-parametrised**: 49 poses (the paper's sequence with 2 steps, twice) and the 60-parameter set
  (base, platform, offsets, sensors, targets), and 25 random poses with 36 parameters;

prints the median and range over seeds of the ratio held-out rms / in-sample rms (the quantity the
warning compares with :data:`hexcal.crossval.GENERALISATION_RATIO`).
"""

from __future__ import annotations

import argparse
import logging
import statistics

import numpy as np

from hexcal.crossval import GENERALISATION_RATIO, cross_validate
from hexcal.examples import example_geometry
from hexcal.kinematics import encoder_readings
from hexcal.measurements import Measurements
from hexcal.simulation import paper_sequence, random_poses, simulate, with_joint_play

SIGMAS = {"sigma_encoder": 1e-3, "sigma_sensor": 1e-3}


def unmodelled(truth, poses, rng) -> Measurements:
    """Readings with noise and two errors the model does not have (see the module)."""
    data = with_joint_play(truth, simulate(truth, poses, noise_encoder=1e-3, noise_sensor=1e-3, rng=rng), 0.02)
    phase = np.random.default_rng(rng).uniform(0, 2 * np.pi, 6)
    true_encoders = encoder_readings(truth, poses)
    encoders = data.encoders + 5e-3 * np.sin(2 * np.pi * true_encoders / 4.0 + phase)
    middle = np.nanmedian(data.sensors, axis=0)
    sensors = data.sensors + 3e-3 * ((data.sensors - middle) / 10.0) ** 2
    return Measurements(encoders=encoders, sensors=sensors, labels=data.labels)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--folds", type=int, default=5)
    args = parser.parse_args()
    logging.getLogger("hexcal").setLevel(logging.ERROR)
    truth, start = example_geometry("reference"), example_geometry("start")
    paper, short = paper_sequence(truth), paper_sequence(truth, steps=2)
    def noisy(seed):
        return simulate(truth, paper, 1e-3, 1e-3, rng=seed)

    def imperfect(seed):
        return unmodelled(truth, paper, seed)

    cases = [
        ("noise only, 241 poses", "base,platform", noisy),
        ("noise only, 241 poses", "base,platform,sensors,targets", noisy),
        ("unmodelled errors, 241 poses", "base,platform", imperfect),
        ("unmodelled errors, 241 poses", "base,platform,offsets,sensors,targets", imperfect),
        ("over-parametrised, 49 poses", "base,platform,offsets,sensors,targets",
         lambda s: simulate(truth, short, 1e-3, 1e-3, rng=s)),
        ("over-parametrised, 25 random poses", "base,platform",
         lambda s: simulate(truth, random_poses(truth, 25, rng=s), 1e-3, 1e-3, rng=s)),
    ]
    print(f"threshold {GENERALISATION_RATIO}; ratio = held-out rms / in-sample rms, {args.folds} folds")
    print(f"{'case':<36} {'free':<40} {'median':>7} {'min':>6} {'max':>6} {'warned':>7}")
    for label, free, make in cases:
        ratios = []
        for seed in range(1, args.seeds + 1):
            check = cross_validate(start, make(seed), args.folds, free=free, **SIGMAS)
            ratios.append(check.ratio)
        warned = sum(r > GENERALISATION_RATIO for r in ratios)
        print(f"{label:<36} {free:<40} {statistics.median(ratios):7.3f} {min(ratios):6.3f} {max(ratios):6.3f} "
              f"{warned:>4}/{len(ratios)}")


if __name__ == "__main__":
    main()
