"""The synthetic images are good enough for SfM: pycolmap registers >= 90 % of them."""

import json

import numpy as np


def test_pycolmap_registers_tiny_town(tiny_town, tmp_path):
    import pycolmap

    images = tiny_town / "images"
    db = tmp_path / "db.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = 2
    pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extraction)
    pycolmap.match_exhaustive(db)
    recs = pycolmap.incremental_mapping(db, images, tmp_path / "sparse")
    n_images = len(list(images.glob("*.jpg")))
    best = max(recs.values(), key=lambda r: r.num_reg_images())
    assert best.num_reg_images() >= 0.9 * n_images

    # the recovered focal length matches the synthetic camera
    cams = json.loads((tiny_town / "cameras.json").read_text())
    cam = next(iter(best.cameras.values()))
    assert abs(cam.focal_length_x - cams["K"][0][0]) / cams["K"][0][0] < 0.05

    # camera centres agree with the truth up to a similarity (shape of the flight is recovered)
    truth = {im["name"]: np.asarray(im["center"]) for im in cams["images"]}
    est, ref = [], []
    for img in best.images.values():
        if img.has_pose:
            est.append(img.projection_center())
            ref.append(truth[img.name])
    est, ref = np.asarray(est), np.asarray(ref)
    # Umeyama similarity, least squares
    me, mr = est.mean(0), ref.mean(0)
    E, R_ = est - me, ref - mr
    U, S, Vt = np.linalg.svd(R_.T @ E / len(est))
    D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / E.var(0).sum()
    resid = ref - (s * est @ R.T + (mr - s * R @ me))
    assert np.sqrt((resid**2).sum(1).mean()) < 0.5  # metres, over a ~40 m flight
