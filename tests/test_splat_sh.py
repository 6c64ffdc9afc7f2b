import math

import pytest
import torch

from gsrecon.core.errors import ShapeError
from gsrecon.splat import eval_sh
from gsrecon.splat.sh import C0, sh_basis


def test_basis_is_orthonormal_on_the_sphere():
    """Monte-Carlo integral of Y_i Y_j over the sphere (area 4 pi) is the identity."""
    g = torch.Generator().manual_seed(0)
    d = torch.randn(400_000, 3, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True)
    Y = sh_basis(3, d)
    gram = 4 * math.pi * (Y.T @ Y) / len(d)
    torch.testing.assert_close(gram, torch.eye(16, dtype=torch.float64), atol=0.02, rtol=0)


def test_degree_zero_is_constant_and_extra_coeffs_ignored():
    coeffs = torch.randn(5, 16, 3)
    dirs = torch.randn(5, 3)
    torch.testing.assert_close(eval_sh(0, coeffs, dirs), C0 * coeffs[:, 0])
    # degree 1 along +z: only the z band (index 2) contributes besides DC
    z = torch.tensor([[0.0, 0.0, 2.0]] * 5)
    torch.testing.assert_close(eval_sh(1, coeffs, z), C0 * coeffs[:, 0] + 0.4886025119029199 * coeffs[:, 2])


def test_gradients_flow_to_coeffs_and_dirs():
    coeffs = torch.randn(4, 16, 3, dtype=torch.float64, requires_grad=True)
    dirs = torch.randn(4, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda c, d: eval_sh(3, c, d), (coeffs, dirs))


def test_shape_errors():
    with pytest.raises(ShapeError, match="degree 2 needs 9"):
        eval_sh(2, torch.zeros(3, 4, 3), torch.zeros(3, 3))
    with pytest.raises(ShapeError, match="dirs must be"):
        eval_sh(1, torch.zeros(3, 4, 3), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="SH degree must be 0..3"):
        eval_sh(4, torch.zeros(3, 25, 3), torch.zeros(3, 3))
