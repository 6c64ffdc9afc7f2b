"""`gsrecon register / fuse / mesh / precision` on files, and their bad-input messages."""

import json

import numpy as np
import pytest

from gsrecon.cli import main
from gsrecon.core.io.clouds import PointCloud, read_ply, write_ply

from test_fusion import building_clouds, random_similarity


@pytest.fixture(scope="module")
def clouds(tiny_town, tmp_path_factory):
    d = tmp_path_factory.mktemp("fusion_cli")
    rng = np.random.default_rng(2)
    uav, tls, corners, _ = building_clouds(tiny_town, rng)
    truth = random_similarity(rng)
    write_ply(d / "uav.ply", PointCloud(truth.apply(uav)))
    write_ply(d / "tls.ply", PointCloud(tls))
    err = rng.normal(0, 0.4, corners.shape)
    rows = ["name,xs,ys,zs,xt,yt,zt"] + [
        f"R#{i}," + ",".join(f"{v:.4f}" for v in (*truth.apply(c[None])[0], *(c + e)))
        for i, (c, e) in enumerate(zip(corners, err))]
    (d / "pairs.csv").write_text("\n".join(rows) + "\n")
    return d, truth


def test_register_with_pairs_writes_transform(clouds, capsys):
    d, truth = clouds
    out = d / "reg"
    assert main(["register", "--source", str(d / "uav.ply"), "--target", str(d / "tls.ply"),
                 "--pairs", str(d / "pairs.csv"), "--out", str(out), "-q"]) == 0
    t = json.loads((out / "transform.json").read_text())
    assert {"matrix", "scale", "rotation_deg", "translation", "coarse", "fine"} <= set(t)
    assert {"rmse", "fitness"} <= set(t["coarse"]) and {"rmse", "fitness"} <= set(t["fine"])
    M = np.asarray(t["matrix"])
    np.testing.assert_allclose(M, truth.inverse().matrix, atol=5e-3 * max(1, np.abs(truth.inverse().t).max()))
    reg = read_ply(out / "registered.ply")
    assert len(reg) == len(read_ply(d / "uav.ply"))
    text = capsys.readouterr().out
    assert "R#0" in text and "fine (ICP" in text


def test_register_bad_pairs_file_writes_nothing(clouds, capsys):
    d, _ = clouds
    (d / "bad.csv").write_text("name,xs,ys,zs\nA,1,2,3\n")
    out = d / "reg_bad"
    assert main(["register", "--source", str(d / "uav.ply"), "--target", str(d / "tls.ply"),
                 "--pairs", str(d / "bad.csv"), "--out", str(out)]) == 2
    assert "missing column(s) xt, yt, zt" in capsys.readouterr().err
    assert not out.exists()


def test_register_empty_cloud(clouds, tmp_path, capsys):
    d, _ = clouds
    write_ply(tmp_path / "empty.ply", PointCloud(np.zeros((0, 3))))
    assert main(["register", "--source", str(tmp_path / "empty.ply"), "--target", str(d / "tls.ply"),
                 "--out", str(tmp_path / "o")]) == 2
    assert "source cloud has 0 points" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_fuse_mesh_precision(clouds, tmp_path, capsys):
    d, truth = clouds
    reg = truth.inverse()
    uav = read_ply(d / "uav.ply")
    write_ply(tmp_path / "uav_reg.ply", PointCloud(reg.apply(uav.xyz)))
    assert main(["fuse", str(d / "tls.ply"), str(tmp_path / "uav_reg.ply"), "--out", str(tmp_path / "fused.ply"),
                 "-q"]) == 0
    fused = read_ply(tmp_path / "fused.ply")
    assert set(np.unique(fused.fields["source"])) == {0, 1}
    assert main(["mesh", str(tmp_path / "fused.ply"), "--out", str(tmp_path / "model.stl"), "--set",
                 "poisson_depth=7", "-q"]) == 0
    import trimesh

    assert len(trimesh.load(tmp_path / "model.stl").faces) > 100
    assert main(["mesh", str(tmp_path / "fused.ply"), "--out", str(tmp_path / "model.xyz")]) == 2
    assert "mesh format must be" in capsys.readouterr().err
    (tmp_path / "pts.csv").write_text("name,x,y,z\nA,0,0,0\nB,24.4606,0,0\nC,24.4606,23.7971,0\n")
    (tmp_path / "meas.csv").write_text("from,to,measured_m\nA,B,24.461\nB,C,23.798\n")
    assert main(["precision", "--model", str(tmp_path / "pts.csv"), "--measured", str(tmp_path / "meas.csv"),
                 "--out", str(tmp_path / "table")]) == 0
    assert "| AB | 24.4610 | 24.4606 | +0.0004 |" in capsys.readouterr().out
    assert (tmp_path / "table.csv").read_text().startswith("number,measured_distance_m")


def test_distances_cloud_to_cloud_and_mesh(tmp_path, capsys):
    import trimesh

    box = trimesh.creation.box(extents=(2, 2, 2))
    box.export(str(tmp_path / "box.stl"))
    pts = np.array([[0.0, 0, 2.0], [0, 0, 1.5], [3.0, 0, 0]])  # 1, 0.5, 2 m from the box
    write_ply(tmp_path / "p.ply", PointCloud(pts))
    write_ply(tmp_path / "q.ply", PointCloud(pts + [0, 0, 0.1]))
    assert main(["distances", str(tmp_path / "p.ply"), str(tmp_path / "box.stl")]) == 0
    out = capsys.readouterr().out
    assert "cloud-to-mesh" in out and "mean 1.1667 m" in out
    assert main(["distances", str(tmp_path / "p.ply"), str(tmp_path / "q.ply")]) == 0
    assert "cloud-to-cloud" in capsys.readouterr().out


def test_icp_that_cannot_converge_says_so(clouds):
    from gsrecon.fusion import RegisterConfig, RegistrationError, read_pairs, register

    d, _ = clouds
    with pytest.raises(RegistrationError, match="did not converge in 1 iterations"):
        register(read_ply(d / "uav.ply").xyz, read_ply(d / "tls.ply").xyz, RegisterConfig(icp_max_iterations=1),
                 pairs=read_pairs(d / "pairs.csv"))


def test_run_fuses_a_scan_in_one_crs_from_where_it_lies(tiny_town, tmp_path, capsys):
    """The town's terrestrial scan and airborne lidar share its frame: ICP only, no feature search."""
    from gsrecon.core.crs import SYNTH_TOWN, read_sidecar, same_crs

    out = tmp_path / "run"
    assert main(["run", "--lidar", str(tiny_town / "lidar" / "als.las"), "--tls", str(tiny_town / "lidar" / "tls.ply"),
                 "--out", str(out), "--set", "stages=[fusion]", "--set", "fusion.mesh.poisson_depth=7", "-q"]) == 0
    rep = json.loads((out / "fusion" / "report.json").read_text())
    assert rep["coarse"] == "given (one CRS)"
    # the airborne lidar's point spacing sets the ICP's finest correspondence distance (twice it)
    assert abs(rep["scale"] - 1) < 0.01 and np.abs(rep["translation_m"]).max() < 0.1, rep
    assert rep["kept_per_source"]["tls"] > 0 and rep["kept_per_source"]["uav"] > 0 and rep["mesh_triangles"] > 1000
    for name in ("fused.ply", "registered.ply", "mesh.ply"):
        assert same_crs(read_sidecar(out / "fusion" / name), SYNTH_TOWN), name


def test_run_registers_a_scan_in_its_own_frame_by_pairs(clouds, tmp_path, capsys):
    d, truth = clouds               # uav.ply is the moved cloud here; the pairs map it onto tls.ply
    out = tmp_path / "run"
    assert main(["run", "--tls", str(d / "uav.ply"), "--lidar", str(d / "tls.ply"), "--pairs", str(d / "pairs.csv"),
                 "--out", str(out), "--set", "stages=[fusion]", "--set", "fusion.mesh.poisson_depth=6", "-q"]) == 0
    t = json.loads((out / "fusion" / "transform.json").read_text())
    assert t["coarse"]["method"] == "point pairs"
    M = np.asarray(t["matrix"])
    np.testing.assert_allclose(M, truth.inverse().matrix, atol=5e-3 * max(1, np.abs(truth.inverse().t).max()))
