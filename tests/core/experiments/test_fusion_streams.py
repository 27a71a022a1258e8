"""geocond_core.experiments.fusion (named apart from tests/core/control/test_fusion.py: pytest imports test modules by basename): the edges of a rendered stream, fused as the predictor publishes them."""

from __future__ import annotations

import numpy as np

from geocond_core.control.covariance import load_covariance_model, sidecar_path
from geocond_core.experiments.fusion import stream_edges
from geocond_core.learn.head import load_checkpoint

MODEL = "geocond_core/models/geocond_general.pt"


def test_stream_edges_refine_as_the_predictor_does():
    """With ``refine`` the tuples with a REFINE edge are refined (the same edges, decisions and u), the
    refined edges carry BA's covariance (the file has ba_scales), the others the learned one unchanged."""
    head = load_checkpoint(MODEL)
    cov = load_covariance_model(sidecar_path(MODEL), head.model_id)
    ff = stream_edges("outdoor", 501, head, cov, n_frames=7)
    ref = stream_edges("outdoor", 501, head, cov, n_frames=7, refine=True)
    for key in ("frame_ids", "tuple_id", "u", "decision"):
        np.testing.assert_array_equal(ff[key], ref[key])
    assert not ff["refined"].any() and 0 < ref["refined"].sum() < len(ref["refined"])
    r = ref["refined"]
    assert not np.allclose(ref["T"][r], ff["T"][r])
    np.testing.assert_array_equal(ref["T"][~r], ff["T"][~r])
    np.testing.assert_array_equal(ref["cov_geocond"][~r & (ff["decision"] == ref["decision"])][:, 3:, 3:],
                                  ff["cov_geocond"][~r][:, 3:, 3:])
    assert not np.allclose(ref["var_geocond"][r], ff["var_geocond"][r])
