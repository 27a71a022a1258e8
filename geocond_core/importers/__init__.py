"""Importers: other datasets' camera files -> scene folders (:mod:`geocond_core.scene_folder`).

One module per format, shared writing in :mod:`._write`:

* :func:`import_colmap` -- COLMAP sparse models (text or binary, read with pycolmap);
* :func:`import_nerfstudio` -- nerfstudio / instant-ngp ``transforms.json``;
* :func:`import_pairs` -- SuperGlue / LoFTR relative-pose pair lists;
* :func:`import_sfm` -- reference poses for a folder of photos by pycolmap incremental mapping;
* :func:`import_strecha` -- the Strecha et al. 2008 benchmark (openMVG/SfM_quality_evaluation).

Pixel convention of the output: OpenCV (centre of the top-left pixel at (0, 0)); COLMAP,
nerfstudio and instant-ngp files use (0.5, 0.5) and get ``cx, cy -= 0.5``. Every malformed input
raises :class:`ImportFormatError` with one line naming the file (and the line where there is one).
"""

from ._write import COLMAP_PIXEL_SHIFT, ImportedFrame, ImportFormatError, scale_intrinsics, write_imported_scene
from .colmap import import_colmap
from .nerfstudio import import_nerfstudio
from .pairs import import_pairs
from .sfm import SfmRefused, import_sfm
from .strecha import import_strecha

__all__ = ["COLMAP_PIXEL_SHIFT", "ImportedFrame", "ImportFormatError", "SfmRefused", "import_colmap",
           "import_nerfstudio", "import_pairs", "import_sfm", "import_strecha", "scale_intrinsics",
           "write_imported_scene"]
