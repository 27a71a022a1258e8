"""Learning: the seven conditioning features, the GeoCond head, its training, teachers, baselines,
calibration and the learned edge covariance (layer 4: imports geometry, schemas and backbones only)."""
