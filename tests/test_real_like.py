"""Real-like rigs with nothing stated about the noise: the default estimates it and converges.

Issue 11's held-out variants (``benchmarks/bench_real_like.py --variants``) in miniature.
"""

import numpy as np

from hexcal.calibration import calibrate
from hexcal.geometry import LIMBS, Tracker
from hexcal.simulation import perturb, random_poses, simulate, symmetric_hexapod

FREE = ("base", "platform", "offsets", "scale")


def test_noisy_tracker_nothing_stated_converges_and_estimates_the_tracker_noise():
    """A motion-capture tracker of 0.5 mm and 0.2 degrees beside 5 µm encoders in revolutions, white noise.

    At the 1 µm start sigmas every start stagnates at one cost "far above the noise" (it was reported
    stalled with the 1 µm default as its sigmas, exit 1); two starts at one cost are one minimum, from
    which the sigmas are estimated. The true sigmas are the check (not the fit's own numbers).
    """
    rng = np.random.default_rng(2)
    geometry = symmetric_hexapod(600.0, 350.0, 800.0, sensors=1, stroke=300.0, rng=7)
    scale = 70.0 + rng.uniform(-1.5, 1.5, LIMBS)
    mocap = Tracker("mocap", "pose", np.zeros(6), [5.0, -12.0, 820.0, 0.02, -0.01, 0.5])
    truth = geometry.without_sensors(encoder_scale=scale, strokes=geometry.strokes / scale[:, None], trackers=(mocap,))
    poses = random_poses(truth, 60, rng=rng, position_range=60.0, angle_range=np.radians(8))
    data = simulate(truth, poses, noise_encoder=0.005, noise_tracker=(0.5, np.radians(0.2)), rng=rng)
    start = perturb(perturb(truth, FREE[:3], 5.0, rng=rng), "scale", 0.3, rng=rng)
    result = calibrate(start, data, free=FREE)
    assert result.status == "converged", result.message
    estimated = result.summary()["estimated_sigmas"]
    assert np.isfinite(estimated["encoder"]) and estimated["encoder"] > 0.001
    position, degrees = estimated["mocap"]
    assert abs(position / 0.5 - 1) < 0.2 and abs(degrees / 0.2 - 1) < 0.2
    assert result.summary()["noise_rounds"] < 20  # settled, not stopped by the round limit
