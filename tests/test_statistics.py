"""The one 95 % confidence interval of laenet's reports (:func:`laenet.env.evaluation.confidence_half_width`)."""

from __future__ import annotations

import numpy as np
import pytest

from laenet.env.evaluation import confidence_half_width
from laenet.experiments.common import mean_ci

T_975_3 = 3.182446305284263  # Student-t quantile t_{0.975} with 3 degrees of freedom (printed tables)


def test_half_width_against_the_t_table() -> None:
    values = np.array([1.0, 2.0, 3.0, 4.0])  # mean 2.5, sample std sqrt(5/3)
    assert confidence_half_width(values) == pytest.approx(T_975_3 * np.sqrt(5 / 3) / 2, rel=1e-12)
    assert mean_ci(values) == pytest.approx((2.5, T_975_3 * np.sqrt(5 / 3) / 2), rel=1e-12)


def test_one_sample_has_no_spread() -> None:
    assert confidence_half_width(np.array([7.0])) == 0.0
