"""Tests of geocond_core.prediction: construction, defaults, immutability, validation errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from geocond_core.geometry import axis_angle_to_matrix, look_at, make_se3
from geocond_core.prediction import ROTATION_TOL, Prediction, PredictionError

S, H, W = 3, 6, 8


def _arrays(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    E = look_at(rng.normal(size=(S, 3)) + np.array([0.0, 0.0, -5.0]), np.zeros(3))
    K = np.tile(np.array([[20.0, 0, (W - 1) / 2], [0, 20.0, (H - 1) / 2], [0, 0, 1]]), (S, 1, 1))
    return dict(
        frame_ids=np.array([10, 11, 12]),
        extrinsics=E,
        intrinsics=K,
        depth=(1 + rng.random((S, H, W))).astype(np.float32),
        confidence=rng.random((S, H, W)).astype(np.float32),
        valid=np.ones((S, H, W), bool),
        iterations=np.stack([E, E]),
        lost=np.zeros(S, bool),
    )


def _make(**over) -> Prediction:
    kw = _arrays()
    kw.update(over)
    return Prediction(**kw)


def test_valid_construction_and_properties():
    p = _make(backbone="test/1", tokens=np.zeros((S, 4)), pair_stats={"inlier_ratio": np.ones((S, S))})
    assert (p.S, p.H, p.W, p.L) == (S, H, W, 2)
    assert p.extrinsics.dtype == np.float64 and p.depth.dtype == np.float32
    assert p.frame_ids.dtype == np.int64 and p.valid.dtype == np.bool_
    assert p.index_of(11) == 1
    with pytest.raises(KeyError):
        p.index_of(99)
    assert p.pair_stats["inlier_ratio"].shape == (S, S)


def test_immutable_and_copies_input():
    kw = _arrays()
    depth = kw["depth"]
    p = Prediction(**kw)
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.backbone = "x"  # type: ignore[misc]
    with pytest.raises(ValueError):
        p.depth[0, 0, 0] = 5.0
    depth[0, 0, 0] = 123.0  # the caller's array is not shared
    assert p.depth[0, 0, 0] != 123.0
    with pytest.raises(TypeError):
        p.pair_stats["x"] = np.zeros((S, S))  # type: ignore[index]


def test_adopts_frozen_owned_arrays_without_copy():
    kw = _arrays()
    frozen = {k: kw[k] for k in ("depth", "confidence", "valid", "extrinsics")}
    for a in frozen.values():
        a.setflags(write=False)
    p = Prediction(**kw)
    assert all(getattr(p, k) is a for k, a in frozen.items())  # already immutable: adopted
    q = Prediction(**{**kw, "depth": p.depth, "confidence": p.confidence})  # shared between records
    assert q.depth is p.depth
    view = np.asarray(p.depth).view()  # read-only but not owning: its base could change -> copied
    assert not view.flags.owndata and Prediction(**{**kw, "depth": view}).depth is not view
    bad = kw["depth"].copy()
    bad[1, 2, 3] = np.nan
    bad.setflags(write=False)
    with pytest.raises(PredictionError, match=r"depth\[frame 1 \(id 11\)\]: non-finite"):  # adopted, still checked
        Prediction(**{**kw, "depth": bad})


def test_replace_revalidates_and_keeps_iteration_invariant():
    p = _make()
    q = p.replace(backbone="other")
    assert q.backbone == "other" and q.S == S
    E2 = np.array(p.extrinsics)
    E2[1] = make_se3(axis_angle_to_matrix([0, 1, 0], 5.0), [0.1, 0, 0])
    r = p.replace(extrinsics=E2)
    np.testing.assert_array_equal(r.iterations[-1], E2)
    np.testing.assert_array_equal(r.iterations[0], p.iterations[0])
    with pytest.raises(PredictionError, match="depth"):
        p.replace(depth=-np.ones((S, H, W)))
    with pytest.raises(PredictionError, match="unknown"):
        p.replace(nope=1)


def test_from_arrays_defaults():
    kw = _arrays()
    E34 = kw["extrinsics"][:, :3, :]
    depth = np.array(kw["depth"])
    depth[0, 0, 0] = np.nan
    depth[1, 0, 0] = 0.0
    p = Prediction.from_arrays(E34, kw["intrinsics"][0], depth, lost=[False, False, True])
    assert p.extrinsics.shape == (S, 4, 4) and p.L == 1
    p2 = Prediction.from_arrays(E34, kw["intrinsics"], depth, iterations=np.stack([E34, E34]))
    assert p2.iterations.shape == (2, S, 4, 4)
    np.testing.assert_array_equal(p.frame_ids, np.arange(S))
    assert not p.valid[0, 0, 0] and not p.valid[1, 0, 0] and p.valid[0, 1, 1]
    assert not p.valid[2].any() and p.confidence[2].max() == 0.0
    assert p.confidence[0].min() == 1.0


def test_invalid_depth_values_allowed_where_not_valid():
    kw = _arrays()
    kw["depth"][1, 2, 3] = np.nan
    kw["depth"][1, 2, 4] = -1.0
    kw["valid"][1, 2, 3:5] = False
    Prediction(**kw)


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("extrinsics", np.zeros((S, 3, 4)), r"extrinsics: expected shape \(3, 4, 4\)"),
        ("intrinsics", np.zeros((S, 3)), r"intrinsics: expected shape"),
        ("depth", np.ones((S, H)), r"depth: expected shape"),
        ("confidence", np.ones((S, H, W + 1)), r"confidence: expected shape"),
        ("valid", np.ones((S, H + 1, W), bool), r"valid: expected shape"),
        ("lost", np.zeros(S + 1, bool), r"lost: expected shape"),
        ("iterations", np.zeros((0, S, 4, 4)), r"iterations: expected shape"),
        ("tokens", np.zeros((S + 1, 4)), r"tokens: expected shape"),
        ("pair_stats", {"inlier_ratio": np.zeros((S, S + 1))}, r"pair_stats\['inlier_ratio'\]"),
        ("frame_ids", np.array([[1, 2, 3]]), r"frame_ids: expected shape"),
        ("valid", np.full((S, H, W), 0.5), r"valid: expected a boolean mask"),
        ("frame_ids", np.array([1.5, 2, 3]), r"frame_ids: expected integers"),
        ("backbone", "", r"backbone"),
    ],
)
def test_shape_and_type_errors_name_the_field(field, value, match):
    with pytest.raises(PredictionError, match=match):
        _make(**{field: value})


def test_error_is_value_error():
    assert issubclass(PredictionError, ValueError)


def test_too_few_frames_and_duplicate_ids():
    kw = _arrays()
    with pytest.raises(PredictionError, match="S >= 2"):
        Prediction(**{k: (v[:1] if k != "iterations" else v[:, :1]) for k, v in kw.items()})
    with pytest.raises(PredictionError, match="duplicated id 10 at frames \\[0, 2\\]"):
        _make(frame_ids=np.array([10, 11, 10]))


def test_non_finite_names_frame():
    kw = _arrays()
    kw["extrinsics"][2, 0, 3] = np.nan
    kw["iterations"][-1] = kw["extrinsics"]
    with pytest.raises(PredictionError, match=r"extrinsics\[frame 2 \(id 12\)\]: non-finite"):
        Prediction(**kw)
    kw = _arrays()
    kw["confidence"][1, 0, 0] = np.inf
    with pytest.raises(PredictionError, match=r"confidence\[frame 1 \(id 11\)\]"):
        Prediction(**kw)
    kw = _arrays()
    kw["depth"][0, 0, 0] = np.nan
    with pytest.raises(PredictionError, match=r"depth\[frame 0 \(id 10\)\]: non-finite"):
        Prediction(**kw)
    kw = _arrays()
    kw["intrinsics"][1, 0, 2] = np.inf
    with pytest.raises(PredictionError, match=r"intrinsics\[frame 1 \(id 11\)\]: non-finite"):
        Prediction(**kw)


def test_non_positive_depth_where_valid():
    kw = _arrays()
    kw["depth"][1, 3, 3] = 0.0
    with pytest.raises(PredictionError, match=r"depth\[frame 1 \(id 11\)\]: depth must be > 0"):
        Prediction(**kw)


def test_rotation_orthonormality_tolerance():
    def perturbed(eps: float) -> dict:
        kw = _arrays()
        kw["extrinsics"][1, 0, 0] += eps
        kw["iterations"][-1] = kw["extrinsics"]
        return kw

    # ||R^T R - I||_F for a perturbation eps of one diagonal entry is ~ 2 eps.
    Prediction(**perturbed(0.2 * ROTATION_TOL))
    with pytest.raises(PredictionError, match=r"extrinsics\[frame 1 \(id 11\)\]: rotation not orthonormal"):
        Prediction(**perturbed(2 * ROTATION_TOL))
    kw = _arrays()
    kw["extrinsics"][0, :3, :3] = np.diag([1.0, 1.0, -1.0])  # reflection
    kw["iterations"][-1] = kw["extrinsics"]
    with pytest.raises(PredictionError, match="det"):
        Prediction(**kw)
    kw = _arrays()
    kw["extrinsics"][0, 3, 0] = 0.5
    kw["iterations"][-1] = kw["extrinsics"]
    with pytest.raises(PredictionError, match="last row"):
        Prediction(**kw)


def test_iteration_errors():
    kw = _arrays()
    kw["iterations"][0, 1, 0, 0] = 3.0
    with pytest.raises(PredictionError, match=r"iterations\[0\]\[frame 1 \(id 11\)\]: rotation not orthonormal"):
        Prediction(**kw)
    kw = _arrays()
    kw["iterations"][-1, 2, 0, 3] += 1.0
    with pytest.raises(PredictionError, match=r"iterations\[-1\]\[frame 2 \(id 12\)\]: must equal extrinsics"):
        Prediction(**kw)


def test_focal_and_intrinsics_rows():
    kw = _arrays()
    kw["intrinsics"][2, 1, 1] = 0.0
    with pytest.raises(PredictionError, match=r"intrinsics\[frame 2 \(id 12\)\]: focal lengths must be > 0"):
        Prediction(**kw)
    kw = _arrays()
    kw["intrinsics"][0, 0, 0] = -5.0
    with pytest.raises(PredictionError, match="focal"):
        Prediction(**kw)
    kw = _arrays()
    kw["intrinsics"][0, 2, 0] = 1.0
    with pytest.raises(PredictionError, match="last row must be"):
        Prediction(**kw)


def test_confidence_range_and_lost_frames():
    kw = _arrays()
    kw["confidence"][0, 0, 0] = 1.5
    with pytest.raises(PredictionError, match=r"confidence\[frame 0 \(id 10\)\]: must be normalised"):
        Prediction(**kw)
    kw = _arrays()
    kw["lost"][1] = True
    with pytest.raises(PredictionError, match=r"valid\[frame 1 \(id 11\)\]: lost frame"):
        Prediction(**kw)
    kw["valid"][1] = False
    with pytest.raises(PredictionError, match=r"confidence\[frame 1 \(id 11\)\]: lost frame"):
        Prediction(**kw)
    kw["confidence"][1] = 0.0
    assert Prediction(**kw).lost.tolist() == [False, True, False]


def test_tokens_and_pair_stats_values():
    kw = _arrays()
    tok = np.zeros((S, 4))
    tok[1, 2] = np.nan
    with pytest.raises(PredictionError, match=r"tokens\[frame 1 \(id 11\)\]"):
        Prediction(**kw, tokens=tok)
    st = np.full((S, S), np.nan)
    Prediction(**_arrays(), pair_stats={"x": st})  # NaN = not available
    st[0, 1] = np.inf
    with pytest.raises(PredictionError, match="pair_stats"):
        Prediction(**_arrays(), pair_stats={"x": st})
