"""Replicate sets (:func:`hexcal.calibration.variance.replicate_sets`): what they find, and their cost.

Run: ``python benchmarks/bench_replicates.py [--repeats 9]``.

Sets: per data set the rows, the replicate sets and the rows in them, the sets' spreads in grid cells
(median and largest) and the encoders' replicate sigma. Data: the shipped examples; the paper sequence
(reference robot) with 5 µm encoders and 2 µm ball-bars, 4 draws, and noise-free; the sequence repeated
10 and 100 times (``bench_calibrate.py``'s data, 1 µm); 24,100 random poses, 7 draws (two distinct poses
sharing a grid cell by chance were taken for replicates on draws 1, 4, 5 and 6); the real-like rigs of
``bench_real_like.py`` (their variants, 2 seeds) and the motion-capture rig of ``bench_mocap.py``, all random
poses; the paper sequence (5 mm steps) on the real-like rig with its joint play and with 0.2 mm encoder
backlash (repeats approached from different directions differ more).

Cost: the median time of ``replicate_sets`` on the paper sequence repeated (241 to 241,000 rows) and on
random poses, per row (linear in the rows: flat once the fixed costs are spread, 0.8-1.1 µs from 24,100
rows on at a load of 3.6 on 2 cores), and as a multiple of one ``numpy.argsort`` of an encoder column in
the same process (an n log n sort: the multiple falls with the rows).
"""

from __future__ import annotations

import argparse
import logging
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import bench_mocap
import bench_real_like
from hexcal import io
from hexcal.calibration.variance import REPLICATE_TOLERANCE, noise_model, replicate_sets, replicate_sigmas
from hexcal.examples import example_geometry
from hexcal.simulation import paper_sequence, random_poses, simulate

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def data_sets():
    """(name, geometry, measurements) of every data set counted."""
    reference = example_geometry("reference")
    shipped = (("freehex_start.toml", "freehex_paper.csv"), ("reallike_start.toml", "reallike_session1.csv"))
    for start, readings in shipped:
        geometry = io.load_geometry(EXAMPLES / start)
        yield f"examples/{readings}", geometry, io.load_measurements(EXAMPLES / readings, geometry)
    sequence = paper_sequence(reference)
    for seed in range(4):
        yield f"paper sequence, 5/2 um, seed {seed}", reference, simulate(
            reference, sequence, noise_encoder=0.005, noise_sensor=0.002, rng=seed)
    yield "paper sequence, noise-free", reference, simulate(reference, sequence)
    rng = np.random.default_rng(1)
    for repeats in (10, 100):
        yield f"paper sequence x {repeats}, 1 um", reference, simulate(
            reference, np.tile(sequence, (repeats, 1)), noise_encoder=0.001, noise_sensor=0.001, rng=rng)
    for seed in range(7):
        yield f"24,100 random poses, seed {seed}", reference, simulate(
            reference, random_poses(reference, 24100, rng=seed), noise_encoder=0.001, noise_sensor=0.001, rng=seed)
    for name, rig in bench_real_like.VARIANTS.items():
        for seed in range(2):
            truth, _, first, _ = bench_real_like.case(seed, rig)
            yield f"real-like: {name}, seed {seed}", truth, first
    for seed in range(2):
        rng = np.random.default_rng(seed)
        truth = bench_mocap.robot(rng)
        yield f"mocap rig, seed {seed}", truth, simulate(truth, bench_mocap.poses(truth, 108, rng), rng=rng,
                                                          **bench_mocap.NOISE)
    for name in ("real sizes", "backlash"):
        rig = bench_real_like.VARIANTS[name]
        for seed in range(2):
            rng = np.random.default_rng(seed)
            truth = bench_real_like.robot(rng, rig)
            yield (f"paper sequence on the real-like rig ({name}), seed {seed}", truth,
                   bench_real_like.session(truth, paper_sequence(truth, step=5.0), rng, rig=rig))


def spreads(encoders: np.ndarray, sets: np.ndarray) -> np.ndarray:
    """Per set, the rms deviation of its readings from their means per degree of freedom, in grid cells
    (the cell from the whole range, without the gross-reading guard: a display, not the rule)."""
    cell = REPLICATE_TOLERANCE * float(np.ptp(encoders, axis=0).max())
    member = sets >= 0
    values, numbers = encoders[member] / cell, sets[member]
    rows = np.bincount(numbers)
    squares = sum(np.bincount(numbers, (column - (np.bincount(numbers, column) / rows)[numbers]) ** 2)
                  for column in values.T)
    return np.sqrt(squares / (6 * (rows - 1)))


def median_seconds(function, repeats: int) -> float:
    walls = []
    for _ in range(repeats):
        began = time.perf_counter()
        function()
        walls.append(time.perf_counter() - began)
    return statistics.median(walls)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=9, help="timed runs per case (median reported)")
    args = parser.parse_args()
    logging.getLogger("hexcal").setLevel(logging.ERROR)
    load = os.getloadavg()[0]
    print(f"{'data':58s} {'rows':>6s} {'sets':>5s} {'in sets':>7s} {'median':>8s} {'largest':>8s} "
          f"{'encoder sigma':>13s}  (spreads in grid cells)")
    for name, geometry, data in data_sets():
        sets = replicate_sets(data.encoders)
        count = int(sets.max()) + 1
        if count == 0:
            print(f"{name:58s} {data.count:6d} {0:5d}")
            continue
        widths = spreads(data.encoders, sets)
        sigma = replicate_sigmas(geometry, data, noise_model(geometry, data)).get("encoder", (0.0, 0))[0]
        print(f"{name:58s} {data.count:6d} {count:5d} {int(np.sum(sets >= 0)):7d} {np.median(widths):8.2e} "
              f"{widths.max():8.2e} {sigma:13.3g}")
    reference = example_geometry("reference")
    sequence = paper_sequence(reference)
    print(f"\nreplicate_sets, median of {args.repeats}; load average {load:.1f} before, {os.cpu_count()} cores")
    print(f"{'data':32s} {'rows':>8s} {'ms':>9s} {'us per row':>11s} {'x one argsort':>14s}")
    for label, poses in (("paper sequence repeated", None), ("random poses", "random")):
        for repeats in (1, 10, 100, 1000):
            count = 241 * repeats
            drawn = np.tile(sequence, (repeats, 1)) if poses is None else random_poses(reference, count, rng=1)
            encoders = simulate(reference, drawn, noise_encoder=0.001, rng=1).encoders
            seconds = median_seconds(lambda e=encoders: replicate_sets(e), args.repeats)
            column = encoders[:, 0].copy()
            sort = median_seconds(lambda c=column: np.argsort(c), args.repeats)
            print(f"{label:32s} {count:8d} {seconds * 1e3:9.2f} {seconds / count * 1e6:11.3f} {seconds / sort:14.1f}")
    print(f"load average {os.getloadavg()[0]:.1f} after")


if __name__ == "__main__":
    main()
