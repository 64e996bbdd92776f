"""Three layouts of a reconfigurable hexapod in one calibration: time, precision, consistency, re-calibration.

Run: ``python benchmarks/bench_layouts.py [--repeats 5] [--runs 30]``.

The robots of the reproduction's layouts study (:func:`hexcal.reproduce.layout_robots`): the Free-Hex
(paper Table 1) in three layouts, its feet put down 25 mm elsewhere for the second and third, the
paper's 241-pose sequence in each, 1 µm noise on encoders and ball-bars (σ stated). Starts: Table 2
with each layout's feet moved by the same amounts. Measured:

* the wall time (median and least of ``--repeats``, interleaved) of one layout alone and of the three
  together, for two free sets: base,platform (36 alone; 72 together with the base per layout) and
  base,platform,sensors,targets (54 alone; 108 together with base and targets per layout), and the
  ratio together / alone (the three layouts have three times the poses);
* the shared platform joints' predicted σ, together against alone (ratio per coordinate);
* over ``--runs`` noise draws of the 72-parameter joint fit, the std of the normalised errors
  ``(estimate - truth) / reported σ`` of every parameter (1 when the reported σ are honest);
* after a move, the poses :func:`hexcal.design.design_for_target` designs to reach the worst foot σ
  of the feet-only calibration (``--free base``, the platform known) along the paper's 241 poses.
"""

from __future__ import annotations

import argparse
import functools
import logging
import statistics
import time

import numpy as np

from hexcal.analysis import analyze
from hexcal.calibration import calibrate
from hexcal.design import design_for_target
from hexcal.geometry import pack
from hexcal.model.sessions import SessionGeometry
from hexcal.reproduce import layout_robots
from hexcal.simulation import paper_sequence, simulate

SIGMA = 0.001  # mm
OPTIONS = {"sigma_encoder": SIGMA, "sigma_sensor": SIGMA}
SETS = (("base,platform", "base"), ("base,platform,sensors,targets", "base,targets"))


def noisy(truths, rng):
    return [simulate(t, paper_sequence(t), noise_encoder=SIGMA, noise_sensor=SIGMA, rng=rng) for t in truths]


def timed_pair(repeats, first, second):
    """Both calls ``repeats`` times, interleaved (a loaded machine slows both alike): the median and the
    least time of each, and each's result."""
    times, results = ([], []), [None, None]
    for _ in range(repeats):
        for k, function in enumerate((first, second)):
            began = time.perf_counter()
            results[k] = function()
            times[k].append(time.perf_counter() - began)
    return [(statistics.median(t), min(t)) for t in times], results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--runs", type=int, default=30)
    args = parser.parse_args()
    logging.getLogger("hexcal").setLevel(logging.ERROR)
    rng = np.random.default_rng(2026)
    truths, starts = layout_robots(rng)
    data = noisy(truths, rng)
    for free, per_session in SETS:
        ((alone_time, alone_least), (together_time, together_least)), (alone, together) = timed_pair(
            args.repeats, functools.partial(calibrate, starts[0], data[0], free=free, **OPTIONS),
            functools.partial(calibrate, starts, data, free=free, per_session=per_session, **OPTIONS))
        assert alone.converged and together.converged
        print(f"{free}: alone {len(alone.parameter_names)} parameters {1000 * alone_time:.0f} ms "
              f"({alone.iterations} iterations); together ({per_session} per layout) "
              f"{len(together.parameter_names)} parameters, rank {together.rank}, {1000 * together_time:.0f} ms "
              f"({together.iterations} iterations): ratio of medians {together_time / alone_time:.2f}, "
              f"of least times {together_least / alone_least:.2f}")
        platform = [n for n in alone.parameter_names if ".platform." in n and alone.std_by_name()[n] > 0]
        ratio = np.array([together.std_by_name()[n] / alone.std_by_name()[n] for n in platform])
        print(f"  platform σ together / alone: median {np.median(ratio):.2f}, largest {ratio.max():.2f}")
    expanded = SessionGeometry.from_sessions(truths, ("base",))
    normalized = []
    for _ in range(args.runs):
        result = calibrate(starts, noisy(truths, rng), free="base,platform", per_session="base", **OPTIONS)
        true = pack(expanded)[[expanded.layout.index(n) for n in result.parameter_names]]
        normalized.append((result.parameters - true) / result.std)
    print(f"Monte-Carlo, {args.runs} runs x 72 parameters: normalised error std "
          f"{np.std(np.concatenate(normalized)):.3f}")
    moved = truths[1]
    paper = analyze(moved, paper_sequence(moved), "base", SIGMA, SIGMA)
    began = time.perf_counter()
    design = design_for_target(moved, paper.worst_joint[1], "base", SIGMA, SIGMA, rng=1)
    print(f"re-calibration after a move: the paper's 241 poses give a worst foot σ {paper.worst_joint[1]:.4f} mm; "
          f"{len(design.poses)} designed poses give {design.analysis.worst_joint[1]:.4f} mm "
          f"({time.perf_counter() - began:.1f} s to design)")


if __name__ == "__main__":
    main()
