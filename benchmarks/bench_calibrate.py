"""Time ``hexcal.calibrate`` (both methods) against a naive finite-difference baseline.

Run: ``python benchmarks/bench_calibrate.py [--repeats 5] [--profile]``.

Data: the Free-Hex (paper Table 1) on the paper's 241-pose sequence, 1 µm Gaussian noise on every
encoder and sensor reading; start: the paper's Table 2 estimate. Measured, each as the median of
``--repeats`` in-process runs:

* ``ml`` and ``paper`` with 18, 36, 54 and 60 free parameters (``paper`` is skipped with a note when
  :mod:`hexcal.calibration.paper` cannot be imported);
* the naive baseline, 36 parameters: ``scipy.optimize.least_squares`` with a ``'2-point'`` Jacobian over
  the FK residuals (parameters -> batched forward kinematics of every pose -> sensor residuals);
* from a start 1 mm off the truth (every free joint moved by up to 1 mm): ``ml`` and the naive baseline
  on 18 and 36 parameters, the same data, the baseline in the same run (the ratio of issue 13);
* ``ml`` with 36 parameters on 241, 2,410 and 24,100 poses (the sequence repeated, fresh noise).

* for ``ml`` from the Table 2 start (36 parameters) and from 1 mm off (18 and 36): the CPU time spent
  outside its iterations (:func:`hexcal.calibration.ml._fit_stages`, timed by a wrapper in this
  process): the checks, the start's forward kinematics, the noise estimation and the result, which
  issue 13's 1 mm ratio mostly waits on;

* ``hexcal calibrate`` of the shipped example (``examples/freehex_start.toml``, ``freehex_paper.csv``, 36
  parameters) in a fresh interpreter, as a user runs it: imports, reading, calibration and writing.

``--profile`` adds the ``cProfile`` top entries (CPU time) of one ``ml`` run at 241 and at 24,100 poses.

The machine's load average is printed before and after: on a shared machine the wall times grow with
it (the CPU column less so), and figures are comparable only at a like load.
"""

from __future__ import annotations

import argparse
import cProfile
import io as text_io
import logging
import os
import pstats
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from threadpoolctl import threadpool_limits

from hexcal.calibration import calibrate, ml
from hexcal.examples import example_geometry
from hexcal.geometry import pack, unpack
from hexcal.kinematics import forward_kinematics, sensor_distances
from hexcal.simulation import paper_sequence, perturb, simulate

SIGMA = 0.001  # mm
PARAMETER_SETS = {18: "base", 36: "base,platform", 54: "base,platform,sensors,targets",
                  60: "base,platform,offsets,sensors,targets"}
TARGET_241 = 0.008  # s, ml, 36 parameters, Table 2 start
TARGET_RATIO = 100.0  # ml from 1 mm off against the naive baseline, 18 and 36 parameters
TARGET_24100 = 1.3  # s
NEAR_GROUPS = {18: "base", 36: "base,platform"}


def median_seconds(function, repeats: int) -> tuple[float, float, object]:
    """Median wall time and median process (CPU) time of ``repeats`` calls, and the last call's value.

    The CPU time shows what the run itself costs on a machine shared with other work; it exceeds the
    wall time when BLAS uses several threads.
    """
    walls, cpus = [], []
    value = None
    for _ in range(repeats):
        began, began_cpu = time.perf_counter(), time.process_time()
        value = function()
        walls.append(time.perf_counter() - began)
        cpus.append(time.process_time() - began_cpu)
    return statistics.median(walls), statistics.median(cpus), value


def fixed_seconds(start, data, groups: str, repeats: int) -> tuple[float, float]:
    """Median CPU time of ``calibrate(start, data, free=groups)`` and of its part outside the ml iterations.

    The iterations are every call of :func:`hexcal.calibration.ml._fit_stages` (each start's fit and
    the re-fits with the estimated sigmas), timed by wrapping it for these runs.
    """
    inside = [0.0]
    stages = ml._fit_stages

    def timed(*args, **kwargs):
        began = time.process_time()
        try:
            return stages(*args, **kwargs)
        finally:
            inside[0] += time.process_time() - began

    totals, outside = [], []
    ml._fit_stages = timed
    try:
        for _ in range(repeats):
            inside[0], began = 0.0, time.process_time()
            calibrate(start, data, free=groups)
            totals.append(time.process_time() - began)
            outside.append(totals[-1] - inside[0])
    finally:
        ml._fit_stages = stages
    return statistics.median(totals), statistics.median(outside)


def readings(truth, repeats: int, rng):
    """Noisy readings of the paper sequence repeated ``repeats`` times."""
    poses = np.tile(paper_sequence(truth), (repeats, 1))
    return simulate(truth, poses, noise_encoder=SIGMA, noise_sensor=SIGMA, rng=rng)


def naive_baseline(start, data, groups):
    """scipy least_squares, finite-difference Jacobian, FK inside the residual function.

    Run with single-threaded BLAS, like ``calibrate``: the ratio then compares the algorithms, not
    thread counts (and a busy second core does not slow the baseline down 3x).
    """
    initial = pack(start, groups)

    def residuals(values):
        geometry = unpack(start, values, groups)
        poses = forward_kinematics(geometry, data.encoders).poses
        return ((sensor_distances(geometry, poses) - data.sensors) / SIGMA).ravel()

    with threadpool_limits(limits=1, user_api="blas"):
        return least_squares(residuals, initial, jac="2-point", method="trf", xtol=1e-12, ftol=1e-12, gtol=1e-12)


def command_seconds(repeats: int) -> float:
    """Median wall time of ``hexcal calibrate`` on the shipped example, each run in a fresh interpreter."""
    examples = Path(__file__).resolve().parent.parent / "examples"
    with tempfile.TemporaryDirectory() as folder:
        arguments = ["calibrate", str(examples / "freehex_start.toml"), str(examples / "freehex_paper.csv"),
                     "--free", "base,platform", "-o", str(Path(folder) / "out.toml"), "--quiet"]
        code = f"from hexcal.cli import main; raise SystemExit(main({arguments!r}))"
        walls = []
        for _ in range(repeats):
            began = time.perf_counter()
            subprocess.run([sys.executable, "-c", code], check=True)
            walls.append(time.perf_counter() - began)
    return statistics.median(walls)


def paper_available() -> str | None:
    """None when the paper method can run, else why not."""
    try:
        from hexcal.calibration import paper  # noqa: F401
    except ImportError as error:
        return f"paper method skipped: {error}"
    return None


def profile(function, lines: int = 18) -> str:
    profiler = cProfile.Profile(time.process_time)  # CPU time: less disturbed by other work
    profiler.enable()
    function()
    profiler.disable()
    stream = text_io.StringIO()
    pstats.Stats(profiler, stream=stream).sort_stats("tottime").print_stats(lines)
    return stream.getvalue()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per case (median reported)")
    parser.add_argument("--profile", action="store_true", help="print cProfile top entries of ml runs")
    args = parser.parse_args()
    load_before = os.getloadavg()[0]
    logging.getLogger("hexcal").setLevel(logging.ERROR)  # the paper sequence repeats its poses (a warning)
    truth, start = example_geometry("reference"), example_geometry("start")
    rng = np.random.default_rng(1)
    data = readings(truth, 1, rng)

    baseline_seconds, baseline_cpu, baseline = median_seconds(lambda: naive_baseline(start, data, "base,platform"),
                                                max(1, args.repeats // 2))
    rows = [("naive least_squares (2-point)", 36, data.count, baseline_seconds, baseline_cpu,
             baseline.nfev + baseline.njev * 36)]
    methods = ["ml"]
    note = paper_available()
    if note is None:
        methods.append("paper")
    for method in methods:
        for count, groups in PARAMETER_SETS.items():
            try:
                seconds, cpu, result = median_seconds(
                    lambda m=method, g=groups: calibrate(start, data, free=g, method=m), args.repeats)
            except Exception as error:  # a method still being written must not stop the others
                print(f"{method} {groups}: failed: {type(error).__name__}: {error}")
                continue
            rows.append((f"{method}{'' if result.converged else ' (NOT converged)'}", count, data.count,
                         seconds, cpu, result.iterations))
    near_ratios = {}
    fixed = {"36 parameters, Table 2 start": fixed_seconds(start, data, "base,platform", args.repeats)}
    for count, groups in NEAR_GROUPS.items():
        near = perturb(truth, groups, 1.0, rng=np.random.default_rng(count))
        fixed[f"{count} parameters, 1 mm off"] = fixed_seconds(near, data, groups, args.repeats)
        peer_seconds, peer_cpu, peer = median_seconds(lambda g=groups, s=near: naive_baseline(s, data, g),
                                                      max(1, args.repeats // 2))
        seconds, cpu, result = median_seconds(lambda g=groups, s=near: calibrate(s, data, free=g), args.repeats)
        near_ratios[count] = peer_seconds / seconds
        rows.append(("naive, 1 mm off", count, data.count, peer_seconds, peer_cpu, peer.nfev + peer.njev * count))
        rows.append((f"ml, 1 mm off{'' if result.converged else ' (NOT converged)'}", count, data.count, seconds,
                     cpu, result.iterations))
    for repeats in (10, 100):
        many = readings(truth, repeats, rng)
        seconds, cpu, result = median_seconds(lambda d=many: calibrate(start, d, free="base,platform"),
                                         max(1, args.repeats if repeats == 10 else args.repeats // 2))
        rows.append((f"ml{'' if result.converged else ' (NOT converged)'}", 36, many.count, seconds, cpu,
                     result.iterations))

    command = command_seconds(max(3, args.repeats))
    print(f"calibration, Free-Hex, paper sequence, start = paper Table 2, noise {SIGMA * 1000:g} um; "
          f"median of {args.repeats} runs ({max(1, args.repeats // 2)} for the baseline and 24,100 poses); "
          f"load average {load_before:.1f} before, {os.getloadavg()[0]:.1f} after, {os.cpu_count()} cores")
    print(f"{'method':30s} {'params':>6s} {'poses':>6s} {'wall s':>9s} {'cpu s':>9s} {'iter':>6s} "
          f"{'x faster':>9s}  (than the Table 2 baseline; 1 mm off: than its own)")
    peers = {count: seconds for name, count, _, seconds, _, _ in rows if name == "naive, 1 mm off"}
    for name, count, poses, seconds, cpu, iterations in rows:
        reference = peers[count] if "1 mm off" in name else baseline_seconds
        print(f"{name:30s} {count:6d} {poses:6d} {seconds:9.4f} {cpu:9.4f} {iterations:6d} "
              f"{reference / seconds:9.1f}")
    error = float(np.max(np.abs(baseline.x - pack(truth, "base,platform"))))
    print(f"baseline: {baseline.nfev} evaluations + {baseline.njev} finite-difference Jacobians "
          f"(iter column: FK passes), {baseline.message.lower()} largest parameter error vs truth {error:.3g} mm")
    print(f"hexcal calibrate of the shipped example (fresh interpreter, 36 parameters): {command:.2f} s wall, median")
    print("ml outside its iterations (checks, start FK, noise estimation, result; CPU medians): "
          + "; ".join(f"{case} {outside * 1000:.1f} of {total * 1000:.1f} ms"
                      for case, (total, outside) in fixed.items()))
    if note:
        print(note)
    ml_241 = next(s for n, c, p, s, _, _ in rows if n.startswith("ml") and c == 36 and p == data.count)
    ml_24100 = next(s for n, c, p, s, _, _ in rows if n.startswith("ml") and p == 100 * data.count)
    print(f"targets: ml 36 parameters 241 poses {ml_241 * 1000:.1f} ms (target <= {TARGET_241 * 1000:.0f} ms, "
          f"{baseline_seconds / ml_241:.0f}x the baseline); from 1 mm off "
          + ", ".join(f"{near_ratios[c]:.0f}x the baseline for {c}" for c in NEAR_GROUPS)
          + f" (target >= {TARGET_RATIO:.0f}x); 24,100 poses {ml_24100:.2f} s (target <= {TARGET_24100:g} s)")
    if args.profile:
        for repeats in (1, 100):
            profiled = readings(truth, repeats, rng)
            print(f"\ncProfile, ml, 36 parameters, {profiled.count} poses (sorted by own time)")
            print(profile(lambda d=profiled: calibrate(start, d, free="base,platform")))


if __name__ == "__main__":
    main()
