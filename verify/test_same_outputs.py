"""verify/same_outputs.py tells equal runs from different ones (self-test, no artifacts)."""

import json

import same_outputs


def _run(d, volume, wall, vtu=b"<VTKFile/>"):
    d.mkdir()
    (d / "summary.json").write_text(json.dumps({"asphericity": 1e-4, "wall_time_s": wall,
                                                "peak_memory_mb": wall * 10}))
    (d / "timeseries.json").write_text(json.dumps({"volume": [1.0, volume], "wall_s": [0, wall]}))
    (d / "surface_0000.vtu").write_bytes(vtu)
    (d / "run.log").write_text(f"took {wall} s")


def test_timings_aside_equal_runs_are_the_same(tmp_path):
    _run(tmp_path / "a", 2.0, 1.5)
    _run(tmp_path / "b", 2.0, 9.25)
    assert same_outputs.main(tmp_path / "a", tmp_path / "b") == 0


def test_a_changed_value_a_changed_mesh_or_a_missing_file_is_found(tmp_path):
    _run(tmp_path / "a", 2.0, 1.5)
    _run(tmp_path / "value", 2.0 + 1e-15, 1.5)
    _run(tmp_path / "mesh", 2.0, 1.5, vtu=b"<VTKFile />")
    _run(tmp_path / "missing", 2.0, 1.5)
    (tmp_path / "missing" / "surface_0000.vtu").unlink()
    for other in ("value", "mesh", "missing"):
        assert same_outputs.main(tmp_path / "a", tmp_path / other) == 1, other
