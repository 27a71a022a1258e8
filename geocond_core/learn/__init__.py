"""Learning: the seven conditioning features, the GeoCond head, its training, the teachers, the
learned baselines and calibration (layer 4: imports geometry, the schemas and the backbone protocol)."""
