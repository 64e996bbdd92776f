"""Simulated analogues of issue 11's real case: what nothing stated gives, against a careful fit.

Run: ``python benchmarks/bench_real_like.py [--seeds 8] [--rig real-like|second|both] [--variants]``; ``--write DIR``
writes the real-like rig's seed 0 (the shipped ``examples/reallike_*``: start geometry, calibration
session, later session).

The real-like rig (:data:`REAL_LIKE`): a 1 m-class hexapod (base radius 600 mm, platform 350 mm,
height 800 mm), encoders read in motor revolutions (about 70 mm per revolution, one scale per limb),
its pose measured by motion capture (a pose tracker whose frame defines the base frame). Noise:
encoders 5 µm, tracker 0.05 mm and 0.02 degree per axis. On top, errors that are not white noise, a
few tenths of a millimetre:

* joint play (:func:`hexcal.simulation.with_joint_play`): each leg is longer than its encoder says by
  ``0.15 mm tanh(f_i / f_0)``, ``f_i`` the leg's force under a payload (its centre of mass off the
  platform's axis, plus a sideways pull), so the sign follows the force direction and changes over the
  workspace;
* a tracker bias that varies smoothly over the tracker's volume (:func:`hexcal.simulation.with_tracker_bias`:
  0.12 mm, wavelength 400 mm per axis; 0.01 degree in orientation), fixed to the tracker: it moves with it.

Session 1: 108 random poses (+-60 mm, +-8 degrees). Session 2: 60 other poses, the tracker set up again
50 mm and 17 degrees elsewhere. Free: base, platform, offsets, scale (48 parameters); the start: every
joint moved by up to 5 mm, offsets by 5 mm, scales by 0.3 mm/rev (a drawing and a datasheet).

The second rig (:data:`SECOND_RIG`), other unmodelled errors: a 400/250 mm hexapod working 565 mm up
(its zero pose in the base plane), encoders in mm (scales within 0.2 % of 1), a 6-D laser tracker on a
tool 60 mm above the platform (20 µm, 0.002 degree), joint play of 0.3 mm under another load, a tracker
bias of 0.06 mm over a 250 mm wavelength (0.004 degree), 80 poses (+-40 mm, +-10 degrees), a second
session of 50 poses with the tracker set up again 150 mm and 35 degrees elsewhere; the start: joints
and offsets moved by up to 3 mm, scales by 0.2 %.

Compared on session 2 (``hexcal validate --register``: the tracker frame fitted to session 2, then
the rms of the limb lengths at the measured poses, and the rms of the tracker positions predicted at
the poses forward kinematics gives from the encoders): hexcal with nothing stated (the default: sigmas
estimated), hexcal given the true white-noise sigmas, hexcal with the old 1 µm default, and plain least
squares on the limb residuals at the tracker-measured poses (what users of such robots run). The
default against plain least squares is also stated paired, seed by seed (the same data for both):
each seed's ratio, their median with a bootstrap 95 % interval, and on how many seeds the default wins.

``--variants``: the real-like rig varied where nothing was tuned (:data:`VARIANTS`), each line the
default's paired ratios to plain least squares and to the true noise stated, and its estimated sigmas.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import statistics
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from bench_mocap import least_squares_baseline
from hexcal import io
from hexcal.calibration import calibrate
from hexcal.geometry import LENGTH_UNITS, LIMBS, Tracker, pack
from hexcal.kinematics import leg_lengths
from hexcal.rotation import rotation_matrix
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


@dataclass(frozen=True)
class Rig:
    """One simulated robot with its instruments' noise and its unmodelled errors."""

    name: str
    encoder_sigma: float                   # length units
    tracker_sigma: tuple[float, float]     # length units, radians
    play: float                            # joint play, length units
    load: dict                             # centre (platform frame) and force direction of the payload
    bias: float                            # tracker bias amplitude, length units
    bias_angle: float                      # radians
    wavelength: float                      # of the tracker bias, length units
    second_frame: np.ndarray               # the tracker set up again for session 2
    poses: tuple[int, int]                 # poses in sessions 1 and 2
    start_error: tuple[float, float]       # the start: joints and offsets moved by up to, scales by up to
    tracker_scale: float = 0.0             # the tracker reads x (1 + this) and y (1 - this) times (its axes)
    backlash: float = 0.0                  # an encoder reads this much more moving out than moving in
    units: str = "mm"                      # "m": the rig drawn in mm, given in metres
    robot: str = "real-like"               # which robot (:func:`robot`): "real-like" or "second"


REAL_LIKE = Rig("real-like", encoder_sigma=0.005, tracker_sigma=(0.05, float(np.radians(0.02))), play=0.15,
                load={"centre": (120.0, -60.0, 900.0), "force": (0.4, 0.2, -1.0)},  # off the axis, a sideways pull
                bias=0.12, bias_angle=float(np.radians(0.01)), wavelength=400.0,
                second_frame=np.array([40.0, -25.0, 20.0, 0.05, -0.03, 0.3]), poses=(108, 60),
                start_error=(5.0, 0.3))
SECOND_RIG = Rig("second rig", encoder_sigma=0.005, tracker_sigma=(0.02, float(np.radians(0.002))), play=0.3,
                 load={"centre": (-60.0, 90.0, 150.0), "force": (-0.3, 0.5, -1.0)},
                 bias=0.06, bias_angle=float(np.radians(0.004)), wavelength=250.0,
                 second_frame=np.array([-180.0, 110.0, 1340.0, 2.9, 0.1, 1.0]), poses=(80, 50),
                 start_error=(3.0, 0.002), robot="second")
#: The second rig works this far above its base (mm); its zero pose lies in the base plane.
WORKING_HEIGHT = 565.0
RIGS = {"real-like": REAL_LIKE, "second": SECOND_RIG}
#: Held-out variants of the two rigs, none of them tuned to (``--variants``): the instruments' noise
#: far above or far below the unmodelled errors, other unmodelled errors (an anisotropic tracker scale
#: error, direction-dependent encoder backlash), fewer poses, no unmodelled error at all, the robot in
#: metres; the second rig with a noisy tracker and with 40 poses. (A tracker scale error alike on all
#: axes is no test: with base, platform, offsets and scales free the whole robot scales with it.)
VARIANTS = {
    "real sizes": REAL_LIKE,
    "noisy tracker": dataclasses.replace(REAL_LIKE, name="noisy tracker: 0.5 mm, 0.2 degree",
                                         tracker_sigma=(0.5, float(np.radians(0.2)))),
    "precise tracker": dataclasses.replace(REAL_LIKE, name="precise tracker: 5 um, 0.001 degree",
                                           tracker_sigma=(0.005, float(np.radians(0.001)))),
    "tracker scale": dataclasses.replace(REAL_LIKE, name="tracker scale x +2e-3, y -2e-3, no joint play, no bias",
                                         play=0.0, bias=0.0, bias_angle=0.0, tracker_scale=2e-3),
    "backlash": dataclasses.replace(REAL_LIKE, name="encoder backlash 0.2 mm, no joint play", play=0.0,
                                    backlash=0.2),
    "few poses": dataclasses.replace(REAL_LIKE, name="30 calibration poses", poses=(30, 60)),
    "white noise": dataclasses.replace(REAL_LIKE, name="white noise only", play=0.0, bias=0.0, bias_angle=0.0),
    "metres": dataclasses.replace(REAL_LIKE, name="real-like, in metres", units="m"),
    "second, noisy tracker": dataclasses.replace(SECOND_RIG, name="second rig, tracker 0.3 mm, 0.05 degree",
                                                 tracker_sigma=(0.3, float(np.radians(0.05)))),
    "second, 40 poses": dataclasses.replace(SECOND_RIG, name="second rig, 40 calibration poses", poses=(40, 50)),
}


def robot(rng, rig: Rig = REAL_LIKE) -> object:
    """The true robot of ``rig``, nothing stated about noise.

    real-like: a 1 m-class hexapod, encoders in motor revolutions (about 70 mm each), motion capture
    whose frame defines the base frame. second: a 400/250 mm hexapod working 565 mm up (its zero pose
    in the base plane), encoders in mm (scales within 0.2 % of 1), a 6-D laser tracker on a tool 60 mm
    above the platform.
    """
    if rig.robot == "second":
        upright = symmetric_hexapod(400.0, 250.0, WORKING_HEIGHT, sensors=1, stroke=200.0, rng=11)
        # the platform frame in the plane of the platform joints, 1 mm above the base joints' on average
        # (the side forward kinematics takes its height-fit start on)
        rise = float(np.mean(upright.platform_joints[:, 2] - upright.base_joints[:, 2]))
        drop = np.array([0.0, 0.0, rise - 1.0])
        tracker = Tracker("mocap", "pose", [0.0, 0.0, 60.0, 0.0, 0.0, 0.0], [-30.0, 20.0, 1400.0, 3.1, 0.02, 0.4])
        return upright.without_sensors(platform_joints=upright.platform_joints - drop,
                                       encoder_scale=1.0 + rng.uniform(-2e-3, 2e-3, LIMBS), trackers=(tracker,),
                                       name="second rig (simulated): zero pose in the base plane, laser tracker")
    geometry = symmetric_hexapod(600.0, 350.0, 800.0, sensors=1, stroke=300.0, rng=7)
    scale = 70.0 + rng.uniform(-1.5, 1.5, LIMBS)
    mocap = Tracker("mocap", "pose", np.zeros(6), [5.0, -12.0, 820.0, 0.02, -0.01, 0.5])
    return geometry.without_sensors(encoder_scale=scale, strokes=geometry.strokes / scale[:, None],
                                    trackers=(mocap,),
                                    name="real-like hexapod (simulated): encoders in revolutions, motion capture")


def session(truth, poses, rng, frame=None, rig: Rig = REAL_LIKE):
    """Readings with white noise, joint play, backlash, a tracker scale error and bias (the tracker at ``frame``)."""
    tracker = truth.trackers[0] if frame is None else dataclasses.replace(truth.trackers[0], frame=frame)
    robot_now = truth.replace(trackers=(tracker,))
    data = simulate(robot_now, poses, noise_encoder=rig.encoder_sigma, noise_tracker=rig.tracker_sigma, rng=rng)
    data = with_joint_play(truth, data, rig.play, **rig.load)
    if rig.backlash:
        # each encoder lags its leg by half the backlash against the way the leg last moved (the poses in order)
        lengths = leg_lengths(truth, data.true_poses)
        moving_out = np.sign(np.diff(lengths, axis=0, prepend=lengths[:1] - 1.0))
        data = dataclasses.replace(data, encoders=data.encoders - 0.5 * rig.backlash * moving_out / truth.encoder_scale)
    if rig.tracker_scale:
        readings = data.trackers["mocap"].copy()
        # not alike on every axis: a similarity would only scale the whole calibrated robot with it
        readings[:, :3] *= [1.0 + rig.tracker_scale, 1.0 - rig.tracker_scale, 1.0]
        data = dataclasses.replace(data, trackers={"mocap": readings})
    return with_tracker_bias(data, "mocap", rig.bias, rig.wavelength, rig.bias_angle)


def in_metres(geometry):
    """``geometry`` (in mm) given in metres: every length over 1000, encoder readings as they were."""
    trackers = tuple(dataclasses.replace(t, frame=np.r_[t.frame[:3] / 1000, t.frame[3:]],
                                         tool=np.r_[t.tool[:3] / 1000, t.tool[3:]]) for t in geometry.trackers)
    return geometry.replace(base_joints=geometry.base_joints / 1000, platform_joints=geometry.platform_joints / 1000,
                            offsets=geometry.offsets / 1000, encoder_scale=geometry.encoder_scale / 1000,
                            trackers=trackers, units="m")


def data_in_metres(data):
    """Readings (tracker positions in mm) in metres."""
    trackers = {name: np.c_[values[:, :3] / 1000, values[:, 3:]] for name, values in data.trackers.items()}
    true_poses = None if data.true_poses is None else np.c_[data.true_poses[:, :3] / 1000, data.true_poses[:, 3:]]
    return dataclasses.replace(data, trackers=trackers, true_poses=true_poses)


def case(seed: int, rig: Rig = REAL_LIKE):
    """The truth, the start estimate and the two sessions of one seed."""
    rng = np.random.default_rng(seed)
    truth = robot(rng, rig)
    first = session(truth, poses(truth, rig.poses[0], rng, rig), rng, rig=rig)
    second = session(truth, poses(truth, rig.poses[1], rng, rig), rng, frame=rig.second_frame, rig=rig)
    start = perturb(perturb(truth, FREE[:3], rig.start_error[0], rng=rng), "scale", rig.start_error[1], rng=rng)
    if rig.units == "m":
        return in_metres(truth), in_metres(start), data_in_metres(first), data_in_metres(second)
    return truth, start, first, second


def poses(geometry, count, rng, rig: Rig = REAL_LIKE):
    """Random poses: real-like +-60 mm and +-8 degrees; second rig +-40 mm and +-10 degrees at its working height."""
    if rig.robot != "second":
        return random_poses(geometry, count, rng=rng, position_range=60.0, angle_range=np.radians(8))
    # drawn for the robot with its platform frame at the working height (strokes checked there), then
    # moved to the frame in the platform joints' plane: h = h_up + R (0, 0, height)
    lift = np.array([0.0, 0.0, WORKING_HEIGHT])
    upright = geometry.replace(platform_joints=geometry.platform_joints + lift)
    drawn = random_poses(upright, count, rng=rng, position_range=40.0, angle_range=np.radians(10))
    drawn[:, :3] += rotation_matrix(drawn[:, 3:]) @ lift
    return drawn


def fits(rig: Rig) -> dict:
    """The sigmas of each hexcal fit compared (in the rig's units)."""
    unit = 1.0 / LENGTH_UNITS[rig.units]
    return {
        "hexcal, nothing stated": {},
        "hexcal, true noise stated": {"sigma_encoder": rig.encoder_sigma * unit,
                                      "sigma_tracker": (rig.tracker_sigma[0] * unit, rig.tracker_sigma[1])},
        "hexcal, old 1 µm default": {"sigma_encoder": 0.001 * unit,
                                     "sigma_tracker": (0.001 * unit, float(np.radians(0.01)))},
    }


FITS = fits(REAL_LIKE)
PLAIN = "plain least squares (limbs at tracker poses)"


def one_seed(seed: int, rig: Rig = REAL_LIKE) -> dict:
    truth, start, first, second = case(seed, rig)
    geometries = {}
    for label, sigmas in fits(rig).items():
        result = calibrate(start, first, free=FREE, **sigmas)
        geometries[label] = result.geometry
        if label == "hexcal, nothing stated":
            estimated = result.summary()["estimated_sigmas"]
            status = result.status
    geometries[PLAIN] = least_squares_baseline(start, first)
    row = {"seed": seed, "status": status, "estimated": estimated}
    for label, geometry in [*geometries.items(), ("truth", truth)]:
        checked = validate(geometry, second, register=True)
        row[label] = checked.limbs["mocap"]["all"]["rms"]
        row[label + " tracker"] = checked.prediction_rms
        row[label + " joint"] = float(np.max(np.abs(pack(geometry, FREE[:2]) - pack(truth, FREE[:2]))))
    return row


#: Bootstrap resamples of the seeds for the interval of the median ratio.
BOOTSTRAP = 10_000


def paired(ratios, rng) -> dict:
    """The paired comparison over seeds of one fit against plain least squares: ``ratios`` (fit / plain).

    Returns the median ratio, its percentile-bootstrap 95 % interval (the seeds resampled with
    replacement :data:`BOOTSTRAP` times), how many seeds the fit wins (ratio below 1) and the two-sided
    sign test's p-value of that count (no difference: each seed a fair coin).
    """
    from scipy.stats import binomtest

    ratios = np.asarray(ratios, dtype=float)
    medians = np.median(ratios[rng.integers(0, len(ratios), (BOOTSTRAP, len(ratios)))], axis=1)
    low, high = np.percentile(medians, [2.5, 97.5])
    wins = int(np.sum(ratios < 1.0))
    return {"median": float(np.median(ratios)), "low": float(low), "high": float(high), "wins": wins,
            "seeds": len(ratios), "sign_p": float(binomtest(wins, len(ratios)).pvalue)}


def print_paired(rows, label: str) -> None:
    """Per seed, the ratio of ``label``'s later-session rms to plain least squares', and :func:`paired`."""
    rng = np.random.default_rng(0)
    for metric, suffix in (("later-session limb rms at the tracker poses", ""),
                           ("later-session tracker-position rms at the FK poses", " tracker"),
                           ("worst joint error", " joint")):
        ratios = [r[label + suffix] / r[PLAIN + suffix] for r in rows]
        stats = paired(ratios, rng)
        print(f"{label} / plain least squares, {metric}, per seed: "
              + " ".join(f"{ratio:.4f}" for ratio in ratios))
        print(f"  median {stats['median']:.4f}, bootstrap 95% interval [{stats['low']:.4f}, {stats['high']:.4f}]; "
              f"{label} better on {stats['wins']} of {stats['seeds']} seeds (sign test p = {stats['sign_p']:.2g})")


def write_example(directory: Path) -> None:
    truth, start, first, second = case(0)
    directory.mkdir(parents=True, exist_ok=True)
    io.save_geometry(start, directory / "reallike_start.toml",
                     header="Start estimate of the simulated real-like hexapod (benchmarks/bench_real_like.py, "
                            "seed 0): joints off by up to 5 mm; no noise stated")
    io.save_measurements(first, start, directory / "reallike_session1.csv")
    io.save_measurements(second, start, directory / "reallike_session2.csv")
    io.save_geometry(truth, directory / "reallike_truth.toml", header="The simulated truth (seed 0)")


def print_variants(seeds: int) -> None:
    """Per variant: the default's paired ratios to plain least squares and to the true noise stated, and its sigmas."""
    rng = np.random.default_rng(0)
    default, true = "hexcal, nothing stated", "hexcal, true noise stated"
    print("variant | default/LSQ limb rms [95%] | default/true-noise limb rms [95%] | default/LSQ tracker rms | "
          "default/LSQ worst joint | estimated sigmas (median over seeds: encoder, tracker position, degrees) | "
          "not converged")
    for rig in VARIANTS.values():
        rows = [one_seed(seed, rig) for seed in range(seeds)]
        cells = []
        for against, suffix in ((PLAIN, ""), (true, ""), (PLAIN, " tracker"), (PLAIN, " joint")):
            stats = paired([r[default + suffix] / r[against + suffix] for r in rows], rng)
            cells.append(f"{stats['median']:.3f} [{stats['low']:.3f}, {stats['high']:.3f}]")
        sigmas = np.array([[r["estimated"]["encoder"], *r["estimated"]["mocap"]] for r in rows])
        failed = sum(r["status"] != "converged" for r in rows)
        print(f"{rig.name} | " + " | ".join(cells) + " | "
              + ", ".join(f"{v:.3g}" for v in np.median(sigmas, axis=0))
              + f" (NaN on {int(np.sum(np.isnan(sigmas).any(axis=1)))}) | {failed}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--rig", choices=[*RIGS, "both"], default="both")
    parser.add_argument("--variants", action="store_true", help="the held-out variants of the real-like rig instead")
    parser.add_argument("--write", type=Path, metavar="DIR", help="write seed 0's files there and stop")
    args = parser.parse_args()
    logging.getLogger("hexcal").setLevel(logging.ERROR)
    if args.write:
        write_example(args.write)
        return
    if args.variants:
        print_variants(args.seeds)
        return
    for name in RIGS if args.rig == "both" else [args.rig]:
        rig = RIGS[name]
        rows = [one_seed(seed, rig) for seed in range(args.seeds)]
        labels = [*fits(rig), PLAIN]
        print(f"\n{rig.name}:")
        for row in rows:
            print(f"seed {row['seed']}: {row['status']}, estimated {row['estimated']}; later-session limb rms: "
                  + ", ".join(f"{label} {row[label]:.4f}" for label in labels) + f", truth {row['truth']:.4f}")
        print(f"\n{rig.name}, median over {len(rows)} seeds | later-session limb rms at the tracker poses (mm) | "
              "ratio to plain least squares | tracker-position rms at the FK poses (mm) | ratio | "
              "worst joint error (mm)")
        for label in [*labels, "truth"]:
            print(f"{label} | {statistics.median(r[label] for r in rows):.4f} | "
                  f"{statistics.median(r[label] / r[PLAIN] for r in rows):.4f} | "
                  f"{statistics.median(r[label + ' tracker'] for r in rows):.4f} | "
                  f"{statistics.median(r[label + ' tracker'] / r[PLAIN + ' tracker'] for r in rows):.4f} | "
                  f"{statistics.median(r[label + ' joint'] for r in rows):.3f}")
        print()
        print_paired(rows, "hexcal, nothing stated")


if __name__ == "__main__":
    main()
