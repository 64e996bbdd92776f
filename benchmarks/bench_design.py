"""Predicted precision of designed poses against the paper's sequence, and the time to design them.

Run: ``python benchmarks/bench_design.py [--seeds 3]``. On the Free-Hex (strokes 0-60 mm, 1 µm noise,
36 parameters ``base,platform``) prints, per pose count and criterion, the predicted worst joint
position std of the design (median over seeds), the ratio to the paper's 241-pose sequence (1 mm
steps) and the median wall time of :func:`hexcal.design.design_poses`, within the default limits
(strokes, joint angles up to the zero pose's largest + 15 degrees: 47.5 on the Free-Hex); also with
a 40 degree limit and, for comparison only, with 89 degrees (poses a real hexapod does not reach).
"""

from __future__ import annotations

import argparse
import statistics
import time

from hexcal.analysis import analyze
from hexcal.design import design_poses
from hexcal.examples import example_geometry
from hexcal.simulation import paper_sequence

FREE = "base,platform"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3, help="designs per case (median reported)")
    seeds = range(1, parser.parse_args().seeds + 1)
    geometry = example_geometry()
    paper = analyze(geometry, paper_sequence(geometry), FREE).worst_joint[1]
    print(f"paper sequence, 241 poses: worst joint std {paper * 1000:.1f} µm")
    print(f"{'poses':>5}  {'criterion':<11}  {'angle limit':<11}  {'worst joint (µm)':>16}  {'ratio':>6}  "
          f"{'seconds':>7}")
    cases = [(n, "worst-joint", None) for n in (24, 40, 60, 120)]
    cases += [(60, "D", None), (60, "A", None), (60, "worst-joint", 40.0), (60, "worst-joint", 89.0)]
    for count, criterion, limit in cases:
        worst, seconds = [], []
        for seed in seeds:
            began = time.perf_counter()
            design = design_poses(geometry, count, FREE, rng=seed, criterion=criterion, max_joint_angle=limit)
            seconds.append(time.perf_counter() - began)
            worst.append(design.analysis.worst_joint[1])
        median = statistics.median(worst)
        print(f"{count:>5}  {criterion:<11}  {'default' if limit is None else f'{limit:g} deg':<11}  "
              f"{median * 1000:>16.2f}  {paper / median:>6.1f}  {statistics.median(seconds):>7.2f}")


if __name__ == "__main__":
    main()
