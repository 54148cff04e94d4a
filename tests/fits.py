"""What a calibration test checks of its fit, shared by the RFS and Laplace-replay tests."""

from __future__ import annotations

import pytest


def assert_recovers_pd_lambda_sigma_r(out, sensor, rel=0.2):
    """The fitted ``lambda``, ``P_d`` and ``sigma_r`` lie within ``rel`` of the simulator's,
    and the loss went down from the start."""
    p = out.params
    assert float(p.clutter_rate) == pytest.approx(sensor.clutter_rate, rel=rel)
    assert float(p.p_d) == pytest.approx(sensor.p_d, rel=rel)
    assert float(p.sigma_r) == pytest.approx(sensor.sigma_r, rel=rel)
    assert out.losses[-1] < out.losses[0]
