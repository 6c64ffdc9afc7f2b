"""End-to-end on the demo preset (minutes): `make test-slow`."""

import json

import pytest

pytestmark = pytest.mark.slow


def test_demo_town_end_to_end(tmp_path):
    import pycolmap

    from gsrecon.synth.check import check_synth
    from gsrecon.synth import preset, synthesize

    synthesize(preset("demo", seed=0), tmp_path)
    assert check_synth(tmp_path)["ok"]
    images = tmp_path / "images"
    db = tmp_path / "db.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader)
    pycolmap.match_exhaustive(db)
    recs = pycolmap.incremental_mapping(db, images, tmp_path / "sparse")
    n = len(json.loads((tmp_path / "cameras.json").read_text())["images"])
    assert max(r.num_reg_images() for r in recs.values()) >= 0.9 * n
