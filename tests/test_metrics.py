"""Envelope metrics against hand computations on a small envelope, and on a shipped one."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from gebc.metrics import certified_value, envelope_metrics
from gebc.results import ControllerEnvelope, EnvelopeResult, SliceResult

ROOT = Path(__file__).resolve().parents[1]


def small_envelope(limits=("y2", "y2", "cap")) -> ControllerEnvelope:
    values, caps = (2.0, 1.5, 0.5), (50.0, 3.0, 0.5)
    slices = [SliceResult(n + 1, 0.1 * n, 0.1 * (n + 1), v, v + 1e-3, c, lim, 10, 0.1, value=v)
              for n, (v, c, lim) in enumerate(zip(values, caps, limits))]
    return ControllerEnvelope("k", "torque", {}, slices)


def test_metrics_by_hand():
    m = envelope_metrics(small_envelope(), attitudes_deg=(5.0, 8.0, 17.0, 30.0), v_max=10.0,
                         theta_range=(0.15, 0.3))
    assert m.area == pytest.approx(0.1 * (2.0 + 1.5 + 0.5))
    assert m.cap_area == pytest.approx(0.1 * (10.0 + 3.0 + 0.5))           # the first cap clipped at v_max
    assert m.cap_ratio == pytest.approx(0.4 / 1.35)
    assert m.values == pytest.approx((2.0, 1.5, 0.5, 0.0))                # beyond the last slice: 0
    assert float(certified_value(small_envelope(), 0.1)) == 2.0           # an edge counts to the slice below (its proof covers it)
    assert m.min_value == 0.5 and m.cap_binds_from_deg == pytest.approx(math.degrees(0.2))
    assert envelope_metrics(small_envelope(("y2", "cap", "y2"))).cap_binds_from_deg is None
    assert envelope_metrics(small_envelope(("cap",) * 3)).cap_binds_from_deg == 0.0


def test_metrics_of_the_gains_reordered_envelope():
    """The README's table (V at 5, 20, 35 deg) and its cap remark (binds from 28 deg for K2, 31 for K1)."""
    result = EnvelopeResult.load(ROOT / "docs" / "paper-gains-reordered" / "envelope.json")
    k1, k2 = (envelope_metrics(result[name], v_max=result.settings["v_max"]) for name in ("K1", "K2"))
    assert [round(v, 3) for v in k1.values] == [1.659, 1.413, 0.926]
    assert [round(v, 3) for v in k2.values] == [1.987, 1.946, 0.926]
    assert round(k1.cap_binds_from_deg) == 31 and round(k2.cap_binds_from_deg) == 28
    assert k2.area > k1.area > 0 and 0 < k1.cap_ratio < k2.cap_ratio < 1
    assert float(certified_value(result["K2"], 0.0)) == result["K2"].values[0]


def test_metrics_in_the_json_and_the_summary(tmp_path):
    result = EnvelopeResult.load(ROOT / "docs" / "paper-gains-reordered" / "envelope.json")
    data = result.as_dict()
    assert [c["metrics"]["area"] for c in data["controllers"]] == [result.metrics("K1").area, result.metrics("K2").area]
    result.save(tmp_path)
    assert EnvelopeResult.load(tmp_path).metrics("K2") == result.metrics("K2")
    assert "K2: certified area 1.1770 rad^2/s" in result.summary() and "the cap binds from 28.0 deg" in result.summary()
