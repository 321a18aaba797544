"""The JSON Schema files in schemas/ match the pydantic models."""

from pathlib import Path

from mpi_data.schemas import PUBLIC_MODELS, drifted

SCHEMAS = Path(__file__).resolve().parents[1] / "schemas"


def test_schema_files_match_the_models():
    bad = drifted(SCHEMAS)
    assert not bad, f"schemas out of date: {bad}; regenerate with `mpi-data schema schemas`"


def test_drift_is_detected(tmp_path):
    (tmp_path / "box.schema.json").write_text("{}")
    assert "box.schema.json" in drifted(tmp_path)
    assert len(drifted(tmp_path)) == len(PUBLIC_MODELS)
