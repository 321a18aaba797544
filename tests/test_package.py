"""The package's top level: the feature API is reachable as `mpi_data.load_encoder`, and importing is cheap."""

import subprocess
import sys


def test_load_encoder_at_the_top_level():
    import mpi_data
    from mpi_data.model import load_encoder

    assert mpi_data.load_encoder is load_encoder


def test_importing_the_package_does_not_import_torch():
    code = "import sys, mpi_data, mpi_data.records; print('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"
