"""A small synthetic PairTable with a known error model, for unit tests of training/evaluation.

The error grows as the first feature (parallax) falls; native confidence is noise. 30 scenes,
10 pairs each, scene-disjoint splits 10/10/10.
"""

from __future__ import annotations

import numpy as np

from geocond_core.pairtable import PairTable


def synthetic_table(n_scenes: int = 30, pairs_per_scene: int = 40, seed: int = 0) -> PairTable:
    rng = np.random.default_rng(seed)
    P = n_scenes * pairs_per_scene
    scene_idx = np.repeat(np.arange(n_scenes), pairs_per_scene)
    phi = rng.normal(size=(P, 7))
    err = 5.0 * np.exp(1.5 * np.tanh(-phi[:, 0]) + 0.3 * rng.normal(size=P))
    err_ba = err * np.where(phi[:, 1] > 0, 0.5, 1.5)          # BA helps iff covisibility feature > 0
    psi = rng.normal(size=(P, 7))
    psi[:, :4] /= np.linalg.norm(psi[:, :4], axis=1, keepdims=True)
    psi[:, 4:] /= np.linalg.norm(psi[:, 4:], axis=1, keepdims=True)
    split = np.array(["train", "val", "test"])[np.minimum(scene_idx * 3 // n_scenes, 2)]
    cols = {
        "scene": np.array([f"syn-{i:04d}" for i in scene_idx]), "family": np.array(["indoor"] * P),
        "split": split, "tuple_index": np.zeros(P, np.int64), "frame_i": np.zeros(P, np.int64),
        "frame_j": np.ones(P, np.int64), "phi": phi, "psi": psi, "psi_ba": psi.copy(),
        "native": rng.normal(size=P), "inlier_ratio": rng.random(P), "err_ff": err, "err_ba": err_ba,
        "rot_err_ff": err, "trans_err_ff": err, "orbit": err * rng.uniform(0.7, 1.3, P), "cycle": err,
        "gt_overlap": rng.random(P), "gt_parallax": 10 * rng.random(P), "gt_rotation": 90 * rng.random(P),
        "lost": np.zeros(P, bool),
    }
    return PairTable(cols, {"backbone": "synthetic", "name": "synthetic", "families": ["indoor"]})
