"""Offline evaluation: ranking / gate / calibration metrics over pair tables and run summaries of
recorded edges (layer 6)."""
