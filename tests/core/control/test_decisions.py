"""Per-edge decisions: precedence, weights and the capture verdict."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from geocond_core.learn.features import FEATURE_NAMES
from geocond_core.geometry import axis_angle_to_matrix, make_se3
from geocond_core.learn.head import GeoCondHead, GeoCondModel
from geocond_core.prediction import Prediction
from geocond_core.control.decisions import KEEP, PRUNE, REFINE, REQUEST_VIEWS, DecisionPolicy, assess, decide


def _phi(parallax, covis):
    phi = np.zeros((len(parallax), len(FEATURE_NAMES)))
    phi[:, 0], phi[:, 1] = parallax, covis
    return phi


def test_decision_precedence():
    pol = DecisionPolicy(gate_threshold=0.5)
    phi = _phi([5.0, 5.0, 5.0, 0.2, 5.0, 5.0], [0.9, 0.9, 0.9, 0.9, 0.05, 0.9])
    u = np.zeros(6)
    g = np.array([0.2, 0.8, 0.9, 0.9, 0.1, 0.1])
    p = np.array([0.1, 0.1, 0.7, 0.7, 0.6, 0.1])
    lost = np.array([False, False, False, False, False, True])
    d = decide(phi, u, g, p, lost, pol)
    # keep, refine, prune (uncertain beats the gate), views (low parallax), views (low covisibility), lost -> prune
    assert d.tolist() == [KEEP, REFINE, PRUNE, REQUEST_VIEWS, REQUEST_VIEWS, PRUNE]


def test_uncalibrated_models_prune_by_uncertainty():
    pol = DecisionPolicy(gate_threshold=0.5, prune_uncertainty=2.0)
    phi = _phi([5.0, 5.0], [0.9, 0.9])
    d = decide(phi, np.array([1.0, 3.0]), np.array([0.1, 0.1]), np.full(2, np.nan), np.zeros(2, bool), pol)
    assert d.tolist() == [KEEP, PRUNE]
    with pytest.raises(ValueError, match="gate_threshold"):
        DecisionPolicy(gate_threshold=1.5)
    with pytest.raises(ValueError, match="for_model"):
        decide(phi, np.array([1.0, 3.0]), np.array([0.1, 0.1]), np.full(2, np.nan), np.zeros(2, bool), DecisionPolicy())


def _prediction(S: int = 4) -> Prediction:
    R = axis_angle_to_matrix(np.tile([0.0, 1.0, 0.0], (S, 1)), np.linspace(0, 15, S))
    T = make_se3(R, np.stack([np.linspace(0, 0.8, S), np.zeros(S), np.zeros(S)], 1))
    K = np.array([[200.0, 0, 63.5], [0, 200.0, 47.5], [0, 0, 1]])
    depth = np.full((S, 96, 128), 3.0, np.float32)
    return Prediction.from_arrays(T, K, depth, confidence=np.full((S, 96, 128), 0.7, np.float32),
                                  frame_ids=np.arange(S) + 100)


def _model(bias_u: float, calibration=None) -> GeoCondModel:
    torch.manual_seed(0)
    head = GeoCondHead()
    with torch.no_grad():
        for p in head.parameters():
            p.zero_()
        head.u.bias.fill_(bias_u)
    return GeoCondModel(head, np.zeros(14), np.ones(14), calibration=calibration)


def test_assess_weights_and_capture_verdict():
    pred = _prediction()
    low = assess(pred, _model(0.5, {"a": 1.0, "b": -3.0, "tau_deg": 30.0}))
    assert low.pairs.shape == (6, 2) and (low.frame_ids >= 100).all()
    np.testing.assert_allclose(low.weight, np.exp(-0.5))
    np.testing.assert_allclose(low.p_fail, 1 / (1 + np.exp(-(0.5 - 3.0))))
    assert not low.request_views and low.summary()["PRUNE"] == 0
    high = assess(pred, _model(5.0, {"a": 1.0, "b": -3.0, "tau_deg": 30.0}))
    assert high.request_views and (high.weight == 0).all()
    # calibrated mean failure probability above the capture threshold alone triggers a request
    mid = assess(pred, _model(2.9, {"a": 1.0, "b": -3.0, "tau_deg": 30.0}), DecisionPolicy(prune_probability=0.9,
                                                                                          capture_threshold=0.4))
    assert mid.trusted.all() and mid.request_views
    unc = assess(pred, _model(5.0))  # no calibration: p_fail NaN, nothing pruned by default
    assert np.isnan(unc.p_fail).all() and unc.trusted.all() and not unc.request_views


def test_the_gate_threshold_is_the_models_unless_the_policy_sets_one():
    pred = _prediction()
    model = _model(0.5)  # zero weights: g = sigmoid(0) = 0.5 on every pair
    model.gate_threshold = 0.4
    assert (assess(pred, model).decision == REFINE).all()
    model.gate_threshold = 0.6
    assert (assess(pred, model).decision == KEEP).all()
    assert (assess(pred, model, DecisionPolicy(gate_threshold=0.5)).decision == REFINE).all()
    assert DecisionPolicy().for_model(model).gate_threshold == 0.6
    assert DecisionPolicy(gate_threshold=0.3).for_model(model).gate_threshold == 0.3
