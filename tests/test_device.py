"""The fit and the export on any torch device.

On the CPU: the device comes from the config, and no tensor of the training step or of the depth export
is made on torch's default device (they run with ``meta`` as the default, so any tensor made without the
device of its inputs fails to combine with them; that is what would break on a GPU). The ``cuda`` tests
run the same on a GPU where torch sees one, and are skipped elsewhere."""

import pytest
import torch
from test_splat_fit import checker_plane, perturbed, small_cfg, toy_views

from gsrecon.core.errors import ConfigError
from gsrecon.splat import block
from gsrecon.splat.config import DensifyConfig, ExportConfig, PropagationConfig
from gsrecon.splat.device import resolve_device, trainer_device
from gsrecon.splat.export import depth_points
from gsrecon.splat.lightning import SplatModule, evaluate_views

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="torch sees no CUDA GPU")


def test_device_from_config(monkeypatch):
    assert resolve_device("cpu") == torch.device("cpu")
    assert trainer_device(torch.device("cpu")) == {"accelerator": "cpu", "devices": 1}
    assert trainer_device(torch.device("cuda", 1)) == {"accelerator": "gpu", "devices": [1]}
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == resolve_device(None) == torch.device("cpu")
    with pytest.raises(ConfigError, match="sees no CUDA GPU"):
        resolve_device("cuda")
    for bad, match in (("gpu", "unknown device"), ("cuda:x", "must be an integer")):
        with pytest.raises(ConfigError, match=match):
            resolve_device(bad)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert resolve_device("auto") == torch.device("cuda", 0)
    assert resolve_device("CUDA:1") == torch.device("cuda", 1)
    with pytest.raises(ConfigError, match="sees 2 GPU"):
        resolve_device("cuda:2")


def toy_cfg(**kw):
    """The toy fit with every branch of the step on: densification, opacity reset, propagation, L_normal."""
    return small_cfg(propagation=PropagationConfig(interval=4, start_iter=2, stop_iter=12, max_new=50),
                     densify=DensifyConfig(start_iter=2, stop_iter=10, interval=4, grad_threshold=1e-5,
                                           reset_interval=8, max_gaussians=5000), **kw)


class DefaultDeviceGuard(SplatModule):
    """The training step with ``meta`` as torch's default device."""

    def step(self, it):
        with torch.device("meta"):
            return super().step(it)


def test_training_step_makes_every_tensor_on_its_inputs_device(monkeypatch, tmp_path):
    truth = checker_plane()
    views = toy_views(truth)
    monkeypatch.setattr(block, "SplatModule", DefaultDeviceGuard)
    guarded = block.train(perturbed(truth), views, toy_cfg(device="cpu"), extent=6.0, out=tmp_path / "g",
                          logger=False)
    monkeypatch.undo()
    plain = block.train(perturbed(truth), views, toy_cfg(device="cpu"), extent=6.0, out=tmp_path / "p",
                        logger=False)
    assert len(guarded.gaussians) > len(truth)              # densification and propagation ran under the guard
    assert torch.equal(guarded.gaussians.means, plain.gaussians.means)


def test_the_guard_catches_a_tensor_made_on_the_default_device():
    x = torch.ones(3)
    with torch.device("meta"), pytest.raises(RuntimeError, match="device"):
        x + torch.zeros(3)


def test_depth_export_and_evaluation_make_every_tensor_on_their_inputs_device():
    truth = checker_plane()
    views = toy_views(truth)
    cfg = ExportConfig(device="cpu", n_neighbours=2, passes=1)
    plain = depth_points(truth, views, cfg)
    with torch.device("meta"):
        guarded = depth_points(truth, views, cfg)
        metrics = evaluate_views(truth, views[:2], sh_degree=0)
    assert len(plain) > 0 and (guarded.xyz == plain.xyz).all()
    assert metrics["psnr_db"] > 40


@pytest.mark.cuda
@needs_cuda
def test_fit_and_export_on_cuda_agree_with_the_cpu(tmp_path):
    truth = checker_plane()
    views = toy_views(truth)
    runs = {d: block.train(perturbed(truth), views, toy_cfg(device=d, iterations=40), extent=6.0,
                           out=tmp_path / d, logger=False) for d in ("cpu", "cuda")}
    assert runs["cuda"].gaussians.means.device.type == "cpu"      # handed back by the trainer
    psnr = {d: evaluate_views(m.gaussians, views, sh_degree=1)["psnr_db"] for d, m in runs.items()}
    assert abs(psnr["cuda"] - psnr["cpu"]) < 1.0, psnr
    pts = {d: depth_points(truth, views, ExportConfig(device=d, n_neighbours=2, passes=1)) for d in ("cpu", "cuda")}
    assert abs(len(pts["cuda"]) - len(pts["cpu"])) <= 0.02 * len(pts["cpu"]), {d: len(p) for d, p in pts.items()}


def test_ray_tasks_must_reserve_the_gpus_a_cuda_fit_uses(caplog):
    from gsrecon.splat.config import RayConfig
    from gsrecon.splat.fit import _check_ray_device

    with pytest.raises(ConfigError, match="--ray-gpus"):
        _check_ray_device("cuda:0", RayConfig(gpus_per_task=0))
    _check_ray_device("cpu", RayConfig(gpus_per_task=0.5))
    assert "GPUs stay idle" in caplog.text
    _check_ray_device("auto", RayConfig())
