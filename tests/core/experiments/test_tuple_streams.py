"""The tuple-stream pose-graph experiment: the predictor's edges of overlapping tuples, fair accounting."""

from __future__ import annotations

import json

import pytest

from geocond_core.learn.head import load_checkpoint
from geocond_core.experiments.tuple_streams import StreamConfig, tuple_stream_experiment
from geocond_core.reports.tuple_streams import write_tuple_stream_report


def test_one_silent_stream_end_to_end_with_cache(tmp_path):
    model = load_checkpoint("geocond_core/models/geocond_indoor.pt")
    cfg = StreamConfig(n_streams=1, frames=7, width=160, height=120, n_boot=20, backbone="classical-silent")
    cache = tmp_path / "edges.pkl"
    res = tuple_stream_experiment(model, cfg, cache=cache)
    assert res["n_streams"] == 1 and res["n_frames"] == 7  # every frame of the stream, for every method
    assert {m["n"] for m in res["methods"].values()} == {7}
    assert "uniform_unflagged" not in res["methods"]  # the silent backbone flags nothing
    ed = res["edges"]
    assert ed["n"] == 20 and ed["n_flagged"] == 0  # 2 tuples (stride 2) x 10 pairs, pair (2,3),(2,4),(3,4) twice
    assert ed["ause"]["backbone_flag"] == pytest.approx(ed["ause"]["native"])
    for m in res["methods"].values():
        assert 0.0 <= m["within_5"] <= m["within_10"] <= m["localised"] <= 1.0
        assert m["low"] <= m["median"] <= m["high"]
    again = tuple_stream_experiment(model, cfg, cache=cache)  # read back, same numbers
    assert again["methods"] == res["methods"]
    paths = write_tuple_stream_report(tmp_path / "r", {"classical-silent": res}, "t", "cmd")
    text = paths["report"].read_text()
    assert "over the same 7 frames" in text and "GeoCond-weighted" in text
    assert json.loads(paths["metrics"].read_text())["classical-silent"]["n_frames"] == 7


def test_stream_config_validation():
    with pytest.raises(ValueError, match="n_streams"):
        StreamConfig(n_streams=0)
    with pytest.raises(ValueError, match="tuple_size"):
        StreamConfig(frames=3)
