"""Data: scene folders, importers of public formats, the synthetic renderer and the pair-table builder
(layer 6: drives backbones, teachers and refinement over scenes)."""
