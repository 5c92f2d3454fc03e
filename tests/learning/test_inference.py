"""NumPy inference: equals torch (float64 and float32), exact ReLU Jacobian, input checks."""

import subprocess
import sys

import numpy as np
import pytest
import torch

from tubempc.errors import InvalidInputError
from tubempc.learning import ResidualModel
from tubempc.training.network import build_mlp


def _torch_reference(model: ResidualModel, xi: np.ndarray, dtype: torch.dtype) -> np.ndarray:
    """The model evaluated by torch eager in `dtype`, standardisation applied explicitly."""
    net = build_mlp(model.info.config.hidden).to(dtype)
    with torch.no_grad():
        linears = [m for m in net if isinstance(m, torch.nn.Linear)]
        for lin, (W, b) in zip(linears, model.layers, strict=True):
            lin.weight.copy_(torch.tensor(W))
            lin.bias.copy_(torch.tensor(b))
        s = model.xi_scaler, model.w_scaler
        x = torch.tensor(xi).to(dtype)
        z = (x - torch.tensor(s[0].mean).to(dtype)) / torch.tensor(s[0].std).to(dtype)
        out = net(z) * torch.tensor(s[1].std).to(dtype) + torch.tensor(s[1].mean).to(dtype)
    return out.numpy().astype(np.float64)


def _inputs(model: ResidualModel, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return model.xi_scaler.mean + model.xi_scaler.std * rng.normal(size=(n, 7))


def test_float64_forward_equals_torch_double(table2_model):
    xi = _inputs(table2_model, 500, seed=0)
    expected = _torch_reference(table2_model, xi, torch.float64)
    scale = np.abs(expected).max()
    # Independent check: torch eager in float64 on the same weights; only rounding differs
    # (folded standardisation, summation order): 1e-10 of the output scale.
    np.testing.assert_allclose(table2_model.predict(xi), expected, rtol=0, atol=1e-10 * scale)


def test_float32_forward_equals_torch_float32(table2_model):
    xi = _inputs(table2_model, 500, seed=1)
    expected = _torch_reference(table2_model, xi, torch.float32)
    scale = np.abs(expected).max()
    # Independent check: torch eager in float32; two float32 evaluations agree to 1e-5 of scale.
    np.testing.assert_allclose(table2_model.predict32(xi), expected, rtol=0, atol=1e-5 * scale)
    assert table2_model.predict32(xi).dtype == np.float64


def test_single_row_has_single_row_shapes(table2_model):
    xi = _inputs(table2_model, 3, seed=2)
    assert table2_model.predict(xi[1]).shape == (4,)
    assert table2_model.jacobian(xi[1]).shape == (4, 7)
    # Same formula row by row; BLAS may order sums differently for one row: 1e-13 relative.
    np.testing.assert_allclose(table2_model.predict(xi[1]), table2_model.predict(xi)[1],
                               rtol=1e-13, atol=0)
    np.testing.assert_allclose(table2_model.jacobian(xi[1]), table2_model.jacobian(xi)[1],
                               rtol=1e-13, atol=1e-13 * np.abs(table2_model.jacobian(xi)).max())


def test_jacobian_equals_central_differences(table2_model):
    xi = _inputs(table2_model, 20, seed=3)
    J = table2_model.jacobian(xi)
    assert J.shape == (20, 4, 7)
    h = 1e-6 * table2_model.xi_scaler.std  # tiny: no ReLU kink is crossed (piecewise linear)
    f = table2_model.predict
    for j in range(7):
        step = np.zeros(7)
        step[j] = h[j]
        fd = (f(xi + step) - f(xi - step)) / (2 * h[j])
        # Independent check: central differences are exact on a linear piece up to rounding
        # eps |w| / h ~ 1e-10 relative; 1e-6 of the column's scale is a clear margin.
        np.testing.assert_allclose(J[:, :, j], fd, rtol=0, atol=1e-6 * np.abs(fd).max())


def test_jacobian_of_selected_inputs_and_in_float32(table2_model):
    """The selected columns of the full Jacobian; float32 within 1e-5 of its scale."""
    xi = _inputs(table2_model, 10, seed=6)
    J = table2_model.jacobian(xi)
    cols = (0, 1, 2, 3, 4)
    np.testing.assert_allclose(table2_model.jacobian(xi, cols), J[:, :, cols], rtol=1e-12,
                               atol=1e-13 * np.abs(J).max())
    J32 = table2_model.jacobian(xi, cols, float32=True)
    assert J32.dtype == np.float64 and J32.shape == (10, 4, 5)
    np.testing.assert_allclose(J32, J[:, :, cols], rtol=0, atol=1e-5 * np.abs(J).max())


def test_jacobian_equals_torch_autograd(small_model):
    xi = _inputs(small_model, 5, seed=4)
    net_input = torch.tensor(xi)

    def f(x):
        s = small_model.xi_scaler, small_model.w_scaler
        h = (x - torch.tensor(s[0].mean)) / torch.tensor(s[0].std)
        for i, (W, b) in enumerate(small_model.layers):
            h = h @ torch.tensor(W).T + torch.tensor(b)
            h = torch.relu(h) if i < len(small_model.layers) - 1 else h
        return h * torch.tensor(s[1].std) + torch.tensor(s[1].mean)

    for k in range(5):
        J_torch = torch.autograd.functional.jacobian(f, net_input[k]).numpy()
        # Independent check: reverse-mode autograd in float64; rounding only (1e-12 relative).
        np.testing.assert_allclose(small_model.jacobian(xi[k]), J_torch, rtol=1e-12,
                                   atol=1e-12 * np.abs(J_torch).max())


@pytest.mark.parametrize("xi", [np.zeros(6), np.zeros((3, 8)), np.zeros((2, 3, 7)),
                                np.array([0, 0, 0, np.nan, 0, 20, 0.8])])
def test_bad_xi_is_refused_naming_xi(small_model, xi):
    for method in (small_model.predict, small_model.predict32, small_model.jacobian):
        with pytest.raises(InvalidInputError, match="^xi:"):
            method(xi)


def test_layers_must_match_the_configured_architecture(small_model):
    layers = list(small_model.layers)
    layers[1] = (layers[1][0][:, :-1], layers[1][1])
    with pytest.raises(InvalidInputError, match="layer 1 weight: expected shape"):
        ResidualModel(tuple(layers), small_model.xi_scaler, small_model.w_scaler,
                      small_model.info)


def test_with_w_err_replaces_only_w_err(small_model):
    new = small_model.with_w_err([[1e-3, 2e-3, 3e-3, 4e-3]])
    np.testing.assert_array_equal(new.info.w_err, [[1e-3, 2e-3, 3e-3, 4e-3]])
    assert new.info.settings == small_model.info.settings
    xi = _inputs(small_model, 4, seed=5)
    np.testing.assert_array_equal(new.predict(xi), small_model.predict(xi))
    with pytest.raises(InvalidInputError, match="^w_err:"):
        small_model.with_w_err([[-1.0, 0.0, 0.0, 0.0]])


def test_inference_and_model_file_do_not_import_torch():
    code = ("import sys, tubempc.learning, tubempc.learning.inference, "
            "tubempc.learning.model_file, tubempc.learning.lowpass; "
            "sys.exit('torch' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
