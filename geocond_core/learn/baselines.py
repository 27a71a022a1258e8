"""Uncertainty baselines the evaluator compares GeoCond with (paper Sec. 4.3).

Scores are "higher = less reliable", one per pair, shape ``(P,)``:

* ``native``: the backbone's native confidence feature (negated mean confidence);
* ``parallax``: the predicted-parallax heuristic, ``-parallax`` (low parallax = unreliable);
* ``inlier``: ``-RANSAC inlier ratio`` of the classical front-end;
* ``orbit``: orbit variance over K = 6 frame permutations (the teacher; K + 1 backbone passes);
* ``cycle``: cycle residual of the pair's independent edge (NaN where it has no triangle);
* ``nll``: predicted log-variance ``s`` of a heteroscedastic Gaussian-NLL head, which models the
  feed-forward pose error as zero-mean Gaussian (:mod:`geocond_core.learn.train`, ``objective="nll"``);
* ``ensemble``: 5 NLL heads (seeds 0..4), ``mean_m sigma_m^2 + var_m sigma_m`` (aleatoric plus
  the members' disagreement; Lakshminarayanan et al. 2017);
* ``mcdropout``: the same over 20 dropout samples of one NLL head (Gal & Ghahramani 2016);
* ``gt_head`` / ``orbit_head``: the error-supervised / orbit-distilled GeoCond heads (teachers ``gt`` /
  ``orbit``; :func:`geocond_core.evaluation.evaluate.learned_baseline_scores` skips the evaluated model's own).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from geocond_core.learn.head import GeoCondModel
from geocond_core.pairtable import PairTable

__all__ = ["ENSEMBLE_SIZE", "MC_SAMPLES", "table_scores", "nll_log_variance", "predictive_variance",
           "mc_dropout_variance"]

ENSEMBLE_SIZE = 5
MC_SAMPLES = 20


def table_scores(table: PairTable) -> dict[str, np.ndarray]:
    """Scores that need no training: native, parallax, inlier, orbit, cycle."""
    return {
        "native": table["native"].astype(np.float64),
        "parallax": -table["phi"][:, 0],
        "inlier": -np.nan_to_num(table["inlier_ratio"], nan=0.0),
        "orbit": table["orbit"].astype(np.float64),
        "cycle": table["cycle"].astype(np.float64),
    }


def _log_variance(model: GeoCondModel, phi: np.ndarray, psi: np.ndarray, train_mode: bool = False) -> np.ndarray:
    x = model.inputs(phi, psi)
    model.head.train(train_mode)
    with torch.no_grad():
        _, s, _ = model.head(x)
    model.head.eval()
    return s.clamp(-12.0, 12.0).double().numpy()


def nll_log_variance(model: GeoCondModel, phi: np.ndarray, psi: np.ndarray) -> np.ndarray:
    """Predicted log-variance ``s`` of an NLL head (``objective="nll"``), ``(P,)``."""
    return _log_variance(model, phi, psi)


def _spread(s: np.ndarray) -> np.ndarray:
    """``mean sigma^2 + var sigma`` over the first axis of log-variances ``s (M, P)``."""
    return np.exp(s).mean(0) + np.exp(s / 2).var(0)


def predictive_variance(models: Sequence[GeoCondModel], phi: np.ndarray, psi: np.ndarray) -> np.ndarray:
    """Deep-ensemble score ``mean_m sigma_m^2 + var_m sigma_m``, ``(P,)``."""
    return _spread(np.stack([_log_variance(m, phi, psi) for m in models]))


def mc_dropout_variance(model: GeoCondModel, phi: np.ndarray, psi: np.ndarray, samples: int = MC_SAMPLES,
                        seed: int = 0) -> np.ndarray:
    """MC-dropout score ``mean sigma^2 + var sigma`` over ``samples`` stochastic passes (seeded), ``(P,)``."""
    state = torch.random.get_rng_state()
    torch.manual_seed(seed)
    try:
        s = np.stack([_log_variance(model, phi, psi, train_mode=True) for _ in range(samples)])
    finally:
        torch.random.set_rng_state(state)
    return _spread(s)
