"""The root of GeoCond's known errors, and the size limits that guard its inputs.

Every error the project raises for bad *input* (a malformed scene folder, a refused checkpoint,
a damaged bag, a bad parameter or argument) derives from :class:`GeoCondError`, so the
``geocond`` command line (:func:`geocond_core.cli.main`) can turn it into one line
``geocond <command>: error: <what and where>`` and exit status 2, while a bug still shows its
traceback. Subclasses keep their historical second base (``ValueError`` for most, ``RuntimeError``
for bag damage) so existing ``except ValueError`` handlers keep working.

:class:`Limits` holds the size guards (image pixels, frames, file sizes). Defaults are generous
for this project's data and can be raised per process with environment variables
(``GEOCOND_MAX_IMAGE_PIXELS``, ``GEOCOND_MAX_FRAMES``, ``GEOCOND_MAX_FILE_BYTES``,
``GEOCOND_MAX_JSON_BYTES``) or per call where a function takes a ``limits`` argument.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

__all__ = ["GeoCondError", "InputError", "SizeLimitError", "Limits", "limits"]


class GeoCondError(Exception):
    """Root of the errors caused by bad input; the message names what is wrong and where."""


class InputError(GeoCondError, ValueError):
    """Bad input that has no more specific class (an argument, a file, a folder)."""


class SizeLimitError(InputError):
    """An input larger than a configured size guard (:class:`Limits`)."""


def _env_int(name: str, default: int) -> int:
    raw = os.environ.get(name)
    if raw is None or raw == "":
        return default
    try:
        value = int(float(raw))
    except ValueError:
        raise InputError(f"{name}: expected a positive integer, got {raw!r}") from None
    if value < 1:
        raise InputError(f"{name}: expected a positive integer, got {raw!r}")
    return value


@dataclass(frozen=True)
class Limits:
    """Size guards on inputs and outputs (each a positive integer).

    ``max_image_pixels``: W * H of one image read or rendered (default 16.8 M = 4096 x 4096);
    ``max_frames``: frames of one scene folder or one render (default 10000);
    ``max_file_bytes``: one checkpoint / depth map file (default 256 MiB);
    ``max_json_bytes``: one ``scene.json`` (default 64 MiB).
    """

    max_image_pixels: int = 4096 * 4096
    max_frames: int = 10_000
    max_file_bytes: int = 256 * 2**20
    max_json_bytes: int = 64 * 2**20

    @classmethod
    def from_env(cls) -> "Limits":
        """The defaults, overridden by ``GEOCOND_MAX_*`` environment variables."""
        d = cls()
        return cls(max_image_pixels=_env_int("GEOCOND_MAX_IMAGE_PIXELS", d.max_image_pixels),
                   max_frames=_env_int("GEOCOND_MAX_FRAMES", d.max_frames),
                   max_file_bytes=_env_int("GEOCOND_MAX_FILE_BYTES", d.max_file_bytes),
                   max_json_bytes=_env_int("GEOCOND_MAX_JSON_BYTES", d.max_json_bytes))


def limits() -> Limits:
    """The limits in force now (:meth:`Limits.from_env`; read at each call, so tests can set them)."""
    return Limits.from_env()
