"""The energy-management strategies on the vehicle: the controller interface and the on-line
rules, driveability, ECMS, PMP, DP on the vehicle, SDP and its MLP policy, gradient calibration.
Private modules; the API is ``hevjax``.
"""
