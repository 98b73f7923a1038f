"""Straightforward vectorised implementations of parcal's calibration models (the peers).

What a competent user would write with numpy / scipy for the same models, batched
over poses, with analytic Jacobians and plain Gauss-Newton steps solved by
``numpy.linalg.lstsq``: :mod:`bench.peers.linear` (models (i) and (ii)),
:mod:`bench.peers.nonlinear` (section 5.3) and :mod:`bench.peers.end_effector`
(section 5.6). ``bench/speed_vs_peers.py`` times them against
:func:`calibration.api.calibrate` in one run and checks that both give the same
held-out predictions; ``tests/calibration/test_peer_agreement.py`` checks the
agreement in CI. They use the robot description and the SE(3) helpers of
:mod:`kinematics`, nothing of :mod:`calibration`.
"""
