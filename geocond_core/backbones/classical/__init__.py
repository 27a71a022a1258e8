"""The classical CPU backbone (SIFT + two-view geometry + PnP registration), split by stage.

* :mod:`~geocond_core.backbones.classical.records` -- features, two-view geometry and run-result records;
* :mod:`~geocond_core.backbones.classical.keypoints` -- step 1-2: local features and matching;
* :mod:`~geocond_core.backbones.classical.two_view` -- step 3: essential matrix per pair;
* :mod:`~geocond_core.backbones.classical.registration` -- steps 4-6: tracks, PnP, triangulation;
* :mod:`~geocond_core.backbones.classical.backbone` -- :class:`ClassicalBackbone`, the pipeline and
  its prediction (the full contract is that module's docstring).

The geometry it uses (normalised coordinates, essential-matrix decomposition, DLT triangulation,
reprojection) is :mod:`geocond_core.geometry`'s, one implementation each.
"""

from geocond_core.backbones.classical.backbone import ClassicalBackbone
from geocond_core.backbones.classical.keypoints import LIGHTGLUE_HINT, mutual_ratio_matches
from geocond_core.backbones.classical.records import ClassicalResult, FrameFeatures, TwoViewGeometry, _track_observations
from geocond_core.geometry.triangulation import triangulate_dlt

__all__ = ["ClassicalBackbone", "ClassicalResult", "FrameFeatures", "TwoViewGeometry", "mutual_ratio_matches",
           "triangulate_dlt", "LIGHTGLUE_HINT"]
