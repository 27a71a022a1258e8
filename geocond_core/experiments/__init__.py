"""The paper's experiments (capture, streaming, curation, view sets, tuple streams, fusion, ablations)
on one scaffold (:mod:`geocond_core.experiments.scaffold`). Runtime code never imports this package."""
