"""Importers: other datasets' camera files -> scene folders (:mod:`geocond_core.data.scene_folder`).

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

from geocond_core.data.importers._write import COLMAP_PIXEL_SHIFT, ImportedFrame, ImportFormatError, scale_intrinsics, write_imported_scene
from geocond_core.data.importers.colmap import import_colmap
from geocond_core.data.importers.nerfstudio import import_nerfstudio
from geocond_core.data.importers.pairs import import_pairs
from geocond_core.data.importers.sfm import SfmRefused, import_sfm
from geocond_core.data.importers.strecha import import_strecha

__all__ = ["COLMAP_PIXEL_SHIFT", "ImportedFrame", "ImportFormatError", "SfmRefused", "import_colmap",
           "import_nerfstudio", "import_pairs", "import_sfm", "import_strecha", "scale_intrinsics",
           "write_imported_scene"]
