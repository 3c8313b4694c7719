"""Users' own demonstrations into the HALO format: ``halo data import --from lerobot|robomimic``.

>>> from halo_policy.data.importers import ImportSpec, run_import
>>> run_import(ImportSpec("robomimic", "lift/ph/image.hdf5", "data/lift", image_size=64))

See docs/import_export.md for the key mapping flags and what an imported episode holds.
"""

from halo_policy.data.importers.base import DataImportError, ImportSpec, SourceEpisode, run_import

__all__ = ["DataImportError", "ImportSpec", "SourceEpisode", "run_import"]
