"""Synthetic Ego4D-format data with the ground truth in its pixels.

`generate(SynthConfig(root=...))` writes an Ego4D CLI-layout root (v2 `fho_main.json`, v1 `fho_scod_{train,val}.json`,
`ego4d.json`, full-scale videos and clips) plus `synth_truth.json`. Every frame shows its own video frame index as a
barcode (`read_barcode`) and every annotated box as a solid colour rectangle (`find_box`).
"""

from mpi_data.synth.barcode import read_barcode
from mpi_data.synth.big import write_big_fho_main
from mpi_data.synth.config import SynthConfig
from mpi_data.synth.generate import generate
from mpi_data.synth.pixels import find_box

__all__ = ["SynthConfig", "find_box", "generate", "read_barcode", "write_big_fho_main"]
