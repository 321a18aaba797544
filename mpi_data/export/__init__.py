"""In: a finished build (OUT), and for the frames of its rejects the Ego4D root it was made from.
Out: the build in the tools of the field: COCO detection files, a FiftyOne grouped dataset, the FiftyOne App on it.

build     a build read shard by shard for the exports; box conversions (relative, COCO)
coco      `export_coco`: one COCO file per split and frame role, with its images
rejects   the frames of rejects, read again from the root; what cannot carry frames, and why
dataset   `export_fiftyone`: the grouped dataset (slices init, trans, final; rejects tagged `rejected`)
app       FiftyOne started the project's way (no tracking, loopback only); `launch` serves the App
config    `FiftyOneExport`, `ExportError`

`coco` needs nothing beyond the core; `dataset` and `app` need the `view` extra (fiftyone), imported only by them.
"""

from mpi_data.lazy import attach

_NAMES = {"export_coco": ".coco", "export_fiftyone": ".dataset", "FiftyOneExport": ".config",
          "ExportError": ".config", "launch": ".app"}
__getattr__, __dir__ = attach(__name__, _NAMES)
__all__ = sorted(_NAMES)
