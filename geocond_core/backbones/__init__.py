"""Backbones: everything that turns a tuple of images into a :class:`~geocond_core.prediction.Prediction`.

* ``classical`` -- :class:`~geocond_core.backbones.classical.ClassicalBackbone`, the CPU
  SIFT + two-view + PnP front-end that runs everywhere (the default).
* ``classical-silent`` -- :class:`~geocond_core.backbones.classical_silent.SilentClassicalBackbone`,
  the same front-end behaving as feed-forward backbones do: no frame is ever flagged lost, every
  pose is finite (best two-view hypothesis with minimal gates, documented fallback pose).
* ``vggt``, ``pi3`` -- adapters *and* optional runners that load a local checkpoint when the
  model's package is installed (:class:`~geocond_core.backbones.vggt.VGGTRunner`,
  :class:`~geocond_core.backbones.pi3.Pi3Runner`); nothing is ever downloaded.
* ``dust3r``, ``mast3r``, ``cut3r``, ``mapanything`` -- adapters only: run the model with its own
  code (global alignment / recurrent inference / ``infer``) and convert the result with the
  ``prediction_from_*`` function named in :data:`BACKBONES`.

Every backbone callable has the protocol ``backbone(images, intrinsics, frame_ids) -> Prediction``
used by :func:`geocond_core.learn.teachers.orbit_variance`. :data:`BACKBONES` also records which
teacher fits a model: permutation-equivariant models (pi3) have zero orbit variance by
construction, so they are labelled with the cycle teacher or ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Mapping

from geocond_core.backbones.feedforward import BackboneUnavailableError, focal_from_pointmap, intrinsics_from_pointmap
from geocond_core.backbones.classical import ClassicalBackbone
from geocond_core.backbones.classical_silent import SilentClassicalBackbone
from geocond_core.backbones.cut3r import prediction_from_cut3r
from geocond_core.backbones.dust3r import (
    dust3r_outputs_from_scene,
    mast3r_outputs_from_scene,
    prediction_from_dust3r,
    prediction_from_mast3r,
)
from geocond_core.backbones.mapanything import prediction_from_mapanything
from geocond_core.backbones.pi3 import Pi3Runner, prediction_from_pi3
from geocond_core.backbones.vggt import VGGTRunner, prediction_from_vggt

__all__ = [
    "BACKBONES",
    "BackboneSpec",
    "BackboneUnavailableError",
    "ClassicalBackbone",
    "Pi3Runner",
    "SilentClassicalBackbone",
    "VGGTRunner",
    "backbone_names",
    "dust3r_outputs_from_scene",
    "focal_from_pointmap",
    "intrinsics_from_pointmap",
    "make_backbone",
    "mast3r_outputs_from_scene",
    "prediction_from_cut3r",
    "prediction_from_dust3r",
    "prediction_from_mapanything",
    "prediction_from_mast3r",
    "prediction_from_pi3",
    "prediction_from_vggt",
]


@dataclass(frozen=True)
class BackboneSpec:
    """Registry entry of one backbone.

    Attributes:
        name: registry key.
        runner: class building a backbone callable (``classical``: no weights; others:
            ``runner(weights_path, **kw)``), or None for adapter-only models.
        adapter: ``prediction_from_*`` converter of the model's native outputs (None: classical).
        needs_weights: the runner needs a local checkpoint path.
        permutation_equivariant: re-ordering the input frames just permutes the outputs.
        teacher: recommended training-label teacher: ``"orbit"`` (frame-permutation orbit
            variance) or ``"cycle"`` (cycle residuals; also for unlabelled data).
        source: upstream repository the adapter follows.
    """

    name: str
    runner: type | None
    adapter: Callable[..., Any] | None
    needs_weights: bool
    permutation_equivariant: bool
    teacher: str
    source: str


BACKBONES: Mapping[str, BackboneSpec] = {
    "classical": BackboneSpec("classical", ClassicalBackbone, None, False, False, "orbit", "geocond_core"),
    "classical-silent": BackboneSpec("classical-silent", SilentClassicalBackbone, None, False, False, "orbit",
                                     "geocond_core"),
    "vggt": BackboneSpec("vggt", VGGTRunner, prediction_from_vggt, True, False, "orbit", "facebookresearch/vggt"),
    "pi3": BackboneSpec("pi3", Pi3Runner, prediction_from_pi3, True, True, "cycle", "yyfz233/Pi3"),
    "dust3r": BackboneSpec("dust3r", None, prediction_from_dust3r, True, False, "orbit", "naver/dust3r"),
    "mast3r": BackboneSpec("mast3r", None, prediction_from_mast3r, True, False, "orbit", "naver/mast3r"),
    "cut3r": BackboneSpec("cut3r", None, prediction_from_cut3r, True, False, "orbit", "CUT3R/CUT3R"),
    "mapanything": BackboneSpec("mapanything", None, prediction_from_mapanything, True, False, "orbit",
                                "facebookresearch/map-anything"),
}
"""Known backbones by name (see :class:`BackboneSpec`)."""


def backbone_names() -> tuple[str, ...]:
    """Registry keys, ``"classical"`` first."""
    return tuple(BACKBONES)


def make_backbone(name: str = "classical", weights: str | None = None, **kw: Any) -> Callable[..., Any]:
    """Build the backbone callable ``(images, intrinsics, frame_ids) -> Prediction`` for ``name``.

    * ``"classical"`` (default): ``ClassicalBackbone(**kw)``; ``"classical-silent"``:
      ``SilentClassicalBackbone(**kw)``; ``weights`` must be None.
    * models with a runner (``"vggt"``, ``"pi3"``): ``Runner(weights, **kw)`` (e.g. ``device``,
      ``num_permutations``); raises :class:`BackboneUnavailableError` naming the missing
      package and/or weights file.
    * adapter-only models: :class:`BackboneUnavailableError` pointing at the adapter.
    * unknown names: ``ValueError`` listing the known ones.
    """
    key = str(name).strip().lower()
    if key not in BACKBONES:
        raise ValueError(f"backbone: unknown {name!r}; expected one of {backbone_names()}")
    spec = BACKBONES[key]
    if spec.runner is None:
        assert spec.adapter is not None
        raise BackboneUnavailableError(
            f"backbone {key!r} is adapter-only: run the model with its own code ({spec.source}) and convert "
            f"its outputs with geocond_core.backbones.{spec.adapter.__name__}(...)"
        )
    if not spec.needs_weights:
        if weights is not None:
            raise ValueError(f"backbone {key!r} takes no weights, got weights={weights!r}")
        return spec.runner(**kw)
    return spec.runner(weights, **kw)
