"""Far starts: every joint moved by up to 200 mm, and two base joints at one point (issue 13's targets).

Run: ``python benchmarks/bench_far_starts.py [--seeds 3,7,11] [--noise 0.0] [--max-iterations 100]``.

The robot is the Free-Hex reference geometry on the paper's sequence of 241 poses (simulated, encoders
and ball-bar with ``--noise`` mm of white noise each, nothing stated). Each seed draws 20 starts with
every base and platform joint moved by a uniform draw of up to 200 mm per coordinate; one more start is
the paper's Table 2 start with base joint 2 put on base joint 1 (the coincident start). Each start is
calibrated for the 36 joint coordinates with the default ``ml`` method and the given total iteration
budget (counted over every restart of one calibration).

For every start it prints whether the fit reached the truth (worst joint error after the rigid
alignment below ``1e-3 + 500 noise`` mm), the status, the iterations used, whether a second start
ended at the first one's minimum (``confirmed``: the misfit check then judges the residuals by
plausibility alone) and the wall time; at the end the count that reached the truth, the median and
worst times, the most iterations a start that reached the truth used (its margin to the budget), and
how many wrong minima were reported as ``converged`` or confirmed by a second start (the issue asks
for none).
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np

from hexcal.calibration import calibrate
from hexcal.examples import example_geometry
from hexcal.geometry import pack
from hexcal.model.frames import align_rigid
from hexcal.simulation import paper_sequence, perturb, simulate

#: How far each joint coordinate is moved at most (mm), issue 13's far start.
FAR_MM = 200.0
#: Starts drawn per seed.
STARTS_PER_SEED = 20


def far_starts(truth, seeds):
    """The ``(label, start)`` pairs: ``STARTS_PER_SEED`` per seed, then the coincident start."""
    starts = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        starts += [(f"seed {seed} #{k}", perturb(truth, "base,platform", FAR_MM, rng)) for k in range(STARTS_PER_SEED)]
    table2 = example_geometry("start")
    base = table2.base_joints.copy()
    base[1] = base[0]
    starts.append(("coincident", table2.replace(base_joints=base)))
    return starts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="3,7,11", help="comma-separated seeds, 20 starts each")
    parser.add_argument("--noise", type=float, default=0.0, help="white noise on encoders and ball-bar (mm)")
    parser.add_argument("--max-iterations", type=int, default=100, help="total budget per calibration")
    args = parser.parse_args()
    logging.disable(logging.WARNING)

    truth = example_geometry("reference")
    data = simulate(truth, paper_sequence(truth), noise_encoder=args.noise, noise_sensor=args.noise, rng=5)
    tolerance = 1e-3 + 500.0 * args.noise
    rows = []
    for label, start in far_starts(truth, [int(s) for s in args.seeds.split(",")]):
        tic = time.perf_counter()
        result = calibrate(start, data, free="base,platform", max_iterations=args.max_iterations)
        seconds = time.perf_counter() - tic
        aligned = align_rigid(result.geometry, truth, base=True, platform=True)
        error = float(np.max(np.abs(pack(aligned) - pack(truth))))
        reached = error < tolerance
        confirmed = bool(result.extra.get("minimum_confirmed", False))
        rows.append((reached, str(result.status), seconds, result.iterations, confirmed))
        print(f"{label:>14}: {'truth' if reached else 'WRONG'}  {result.status!s:<12} "
              f"{result.iterations:4d} iterations{'  confirmed' if confirmed else ''}  {seconds:6.2f} s  "
              f"worst joint error {error:.2g} mm", flush=True)
    reached = [row for row in rows if row[0]]
    wrong = [row for row in rows if not row[0]]
    times = [row[2] for row in rows]
    most = max((row[3] for row in reached), default=0)
    false_success = sum(row[1] == "converged" for row in wrong)
    print(f"reached the truth: {len(reached)} of {len(rows)}; median {np.median(times):.2f} s, "
          f"worst {max(times):.2f} s; most iterations at the truth {most} of {args.max_iterations}; "
          f"wrong minima reported as converged: {false_success}, confirmed by a second start: "
          f"{sum(row[4] for row in wrong)}")


if __name__ == "__main__":
    main()
