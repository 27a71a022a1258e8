"""Deterministic synthetic scenes with exact ground truth.

A numpy ray caster renders textured planes, boxes and cylinders (procedural textures with
edges, corners and letters for feature detectors; Lambertian shading; blur; sensor noise)
and returns uint8 RGB images, float32 z-depth, intrinsics and camera-from-world poses
(OpenCV axes: x right, y down, z forward; metres). Three scene families (``indoor``,
``object``, ``outdoor``) and trajectory regimes from smooth forward motion to 180-degree
jumps. Everything is bit-deterministic for a seed.

>>> from geocond_core.data.synth import render_scene
>>> seq = render_scene("indoor", n_frames=5, trajectory="forward", seed=0)
>>> seq.images.shape, seq.depth.dtype
((5, 240, 320, 3), dtype('float32'))
"""

from __future__ import annotations

from geocond_core.data.synth.primitives import Cylinder, Hit, Quad, box_quads
from geocond_core.data.synth.render import (
    RenderedFrame,
    RenderedSequence,
    camera_rays,
    default_intrinsics,
    render_frame,
    render_scene,
    render_sequence,
)
from geocond_core.data.synth.scenes import FAMILIES, CameraSpace, Light, Scene, make_scene
from geocond_core.data.synth.textures import STYLES, TextureAtlas, make_texture
from geocond_core.data.synth.trajectories import (
    TRAJECTORIES,
    Trajectory,
    look_pose,
    make_trajectory,
    rotation_angle_deg,
)

__all__ = [
    "FAMILIES", "STYLES", "TRAJECTORIES", "CameraSpace", "Cylinder", "Hit", "Light", "Quad",
    "RenderedFrame", "RenderedSequence", "Scene", "TextureAtlas", "Trajectory", "box_quads",
    "camera_rays", "default_intrinsics", "look_pose", "make_scene", "make_texture",
    "make_trajectory", "render_frame", "render_scene", "render_sequence",
    "rotation_angle_deg",
]
