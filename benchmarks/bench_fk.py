"""Time batched forward kinematics against a per-pose SciPy baseline.

Run: ``python benchmarks/bench_fk.py [--repeats 7]``. Prints the median wall and CPU time of
:func:`hexcal.forward_kinematics` on the paper's 241-pose sequence and on 100 copies of it
(24,100 poses, to show the cost per pose stays flat), with one BLAS thread and with BLAS's default,
and of a Python loop calling ``scipy.optimize.least_squares`` (the obvious one-pose-at-a-time
solution) on the 241 poses. The machine's load average is printed before and after: on a shared
machine the wall times grow with it, and figures are comparable only at a like load.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
from scipy.optimize import least_squares
from threadpoolctl import threadpool_limits

from hexcal.examples import example_geometry
from hexcal.kinematics import forward_kinematics, leg_lengths
from hexcal.simulation import paper_sequence, paper_sequence_readings


def median_seconds(function, repeats: int) -> tuple[float, float]:
    """Median wall and median CPU seconds of ``repeats`` calls."""
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        function()
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return statistics.median(wall), statistics.median(cpu)


def scipy_loop(geometry, readings) -> np.ndarray:
    """One ``least_squares`` call per pose, from the zero pose, on the six leg equations."""
    targets = geometry.offsets + geometry.encoder_scale * readings
    poses = np.empty((len(readings), 6))
    for k, target in enumerate(targets):
        poses[k] = least_squares(lambda q, t=target: leg_lengths(geometry, q) - t, np.zeros(6),
                                 xtol=1e-15, ftol=1e-15, gtol=1e-15).x
    return poses


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7, help="timed runs per case (median reported)")
    repeats = parser.parse_args().repeats
    load_before = os.getloadavg()[0]
    geometry = example_geometry()
    readings = paper_sequence_readings(geometry)
    truth = paper_sequence(geometry)
    many = np.tile(readings, (100, 1))
    result = forward_kinematics(geometry, readings)
    assert result.all_converged and np.allclose(result.poses, truth, atol=1e-9)
    baseline_poses = scipy_loop(geometry, readings)
    assert np.allclose(baseline_poses, truth, atol=1e-6)

    def limited(function, threads):
        def run():
            with threadpool_limits(limits=threads, user_api="blas"):
                function()
        return run

    cases = []
    for threads in (1, None):
        label = "1 BLAS thread" if threads else "BLAS default"
        cases += [(f"hexcal FK, {label}", len(poses), limited(lambda p=poses: forward_kinematics(geometry, p), threads))
                  for poses in (readings, many)]
    cases.append(("scipy least_squares loop", len(readings), lambda: scipy_loop(geometry, readings)))
    rows = [(name, count, *median_seconds(function, repeats)) for name, count, function in cases]
    reference = rows[0][2]
    print(f"forward kinematics, Free-Hex, paper sequence; median of {repeats} runs")
    print(f"{'method':28s} {'poses':>7s} {'median s':>10s} {'CPU s':>9s} {'us/pose':>9s} {'x hexcal 241':>13s}")
    for name, count, seconds, cpu in rows:
        print(f"{name:28s} {count:7d} {seconds:10.5f} {cpu:9.5f} {1e6 * seconds / count:9.2f} "
              f"{seconds / reference:13.1f}")
    print(f"largest pose difference scipy vs hexcal: {np.max(np.abs(baseline_poses - result.poses)):.2e}")
    print(f"load average {load_before:.1f} before, {os.getloadavg()[0]:.1f} after, {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
