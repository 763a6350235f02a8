"""The reliability table of a confidence rule, and the rule as a job parameter (API, engine, worker)."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from api_schemas.jobs import JobParams
from mvs.errors import ConfigError
from mvs.evaluation import ReliabilityTable
from mvs.inference import InferenceOptions
from mvs.params import ReconstructParams
from worker.engine import to_reconstruct_params


def test_reliability_table_counts_shares_per_confidence_bin() -> None:
    gt = np.ones((2, 5), dtype=np.float32)
    depth = np.array([[1.0, 1.005, 1.3, 1.0, 0.0], [1.2, 1.001, 1.0, 1.0, 1.0]], dtype=np.float32)
    conf = np.array([[0.05, 0.05, 0.05, 0.95, 0.95], [0.15, 0.15, 0.95, 0.95, 0.55]], dtype=np.float32)
    gt[1, 4] = 0  # no ground truth: not counted
    table = ReliabilityTable()
    table.add(conf, depth, gt)
    assert table.pixels.tolist() == [3, 2, 0, 0, 0, 0, 0, 0, 0, 4]
    shares = table.shares(0.01)
    assert shares[0] == pytest.approx(2 / 3) and shares[1] == pytest.approx(1 / 2) and shares[9] == pytest.approx(3 / 4)
    assert np.isnan(shares[4])
    assert not table.is_monotonic(min_pixels=1)  # 0.67, 0.5, 0.75: falls then rises
    again = ReliabilityTable()
    again.add(np.array([[0.05, 0.95]], np.float32), np.array([[1.5, 1.0]], np.float32), np.ones((1, 2), np.float32))
    assert again.is_monotonic(min_pixels=1)
    with pytest.raises(ConfigError):
        table.shares(0.03)


def test_confidence_rule_is_a_job_parameter_from_the_api_to_the_engine() -> None:
    params = JobParams(confidence="mass", confidence_radius=1)
    engine = to_reconstruct_params(params, "cpu")
    assert engine.confidence == "mass" and engine.confidence_radius == 1
    options = InferenceOptions.of(engine)
    assert options.confidence == "mass" and options.confidence_radius == 1
    assert JobParams().confidence == ReconstructParams().confidence  # one default everywhere
    assert ReconstructParams(confidence="max").confidence == "max"  # the paper's rule stays available
    with pytest.raises(ValidationError):
        JobParams(confidence="median")
    with pytest.raises(ConfigError, match="confidence"):
        ReconstructParams(confidence="median")
