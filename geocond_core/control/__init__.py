"""Control signals the runtime acts on: per-edge decisions, the capture rule, the frame buffer and its
eviction policies, bundle-adjustment refinement, rotation averaging and full-pose fusion (layer 5)."""
