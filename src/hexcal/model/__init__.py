"""The measurement model: what the readings predict at a pose, and how that changes with the geometry.

Every solver (:mod:`hexcal.calibration`), the identifiability analysis (:mod:`hexcal.analysis`), the
pose design (:mod:`hexcal.design`) and the simulation build on these modules; they import none of those.

* :mod:`~hexcal.model.rows`: which residual row of a pose block is which reading;
* :mod:`~hexcal.model.evaluation`: residuals, pose Jacobian and parameter Jacobian (by its nonzero entries);
* :mod:`~hexcal.model.trackers`: pose- and point-tracker rows and their Jacobians;
* :mod:`~hexcal.model.schur`: the 6x6 pose blocks eliminated (the reduced normal equations);
* :mod:`~hexcal.model.uncertainty`: spectra and covariances of the reduced information;
* :mod:`~hexcal.model.information`: the reduced information of a fit, and its covariance in the frame convention;
* :mod:`~hexcal.model.priors`: tolerances from the drawing as weighted equations;
* :mod:`~hexcal.model.frames`: the frames the readings cannot see, and their conventions;
* :mod:`~hexcal.model.sessions`: the geometry of several sessions (per-session parameter groups);
* :mod:`~hexcal.model.setup`: the free set, its layout over the sessions and the frame fix, worked out once
  for a calibration and its analysis alike.
"""
