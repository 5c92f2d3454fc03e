"""Training (Eq. 8): learns a synthetic residual, keeps the best epoch, is deterministic."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from tests.conftest import synthetic_data
from tubempc.errors import InvalidInputError, NumericalError
from tubempc.learning import TrainingConfig, fit_standardiser
from tubempc.training.network import residual_loss, train_residual_model
from tubempc.vehicle import NominalSettings, VehicleParams

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_table2_network_beats_zero_predictor_and_history_matches_numpy():
    xi, w = synthetic_data(2000, seed=0)
    config = TrainingConfig(epochs=30)  # Table II network and optimiser, fewer epochs
    trained = train_residual_model(xi[:1600], w[:1600], xi[1600:], w[1600:], config,
                                   progress=False)
    model = trained.residual_model(NominalSettings(), VehicleParams(), "synthetic")
    pred = model.predict(xi[1600:])
    # Independent check: raw-unit validation MSE against the zero predictor's (sum of squares);
    # the model explains > 95 % of it (30 epochs reach ~99 %).
    mse = ((pred - w[1600:]) ** 2).sum(axis=1).mean()
    mse_zero = (w[1600:] ** 2).sum(axis=1).mean()
    assert mse < 0.05 * mse_zero
    # The recorded best validation loss (torch, float32) is the loss of the returned weights
    # evaluated by the NumPy forward in standardised units; rtol 1e-5 covers float32 rounding.
    z_err = model.w_scaler.apply(pred) - model.w_scaler.apply(w[1600:])
    h = trained.history
    assert h.val_loss[h.best_epoch] == pytest.approx((z_err**2).sum(axis=1).mean(), rel=1e-5)
    assert len(h.train_loss) == len(h.val_loss) == 30
    assert h.train_loss[-1] < 0.2 * h.train_loss[0]


def test_weights_of_best_validation_epoch_are_kept_when_overfitting():
    xi, w = synthetic_data(400, seed=0)
    noisy = w + np.random.default_rng(0).normal(size=w.shape) * 2 * w.std(axis=0)
    config = TrainingConfig(hidden=(64, 64), epochs=15, batch_size=8, lr=3e-3)
    trained = train_residual_model(xi[:40], noisy[:40], xi[200:], w[200:], config,
                                   progress=False)
    h = trained.history
    assert h.best_epoch < config.epochs - 1 and h.val_loss[-1] > 1.2 * min(h.val_loss)
    model = trained.residual_model(NominalSettings(), VehicleParams(), "synthetic")
    z_err = model.w_scaler.apply(model.predict(xi[200:])) - model.w_scaler.apply(w[200:])
    # Independent check: the returned weights reproduce the best, not the last, val loss.
    assert (z_err**2).sum(axis=1).mean() == pytest.approx(min(h.val_loss), rel=1e-5)


def test_early_stopping_ends_patience_epochs_after_the_best_and_keeps_its_weights():
    xi, w = synthetic_data(400, seed=0)
    noisy = w + np.random.default_rng(0).normal(size=w.shape) * 2 * w.std(axis=0)
    base = TrainingConfig(hidden=(64, 64), epochs=40, batch_size=8, lr=3e-3)
    full = train_residual_model(xi[:40], noisy[:40], xi[200:], w[200:], base, progress=False)
    stopped = train_residual_model(xi[:40], noisy[:40], xi[200:], w[200:],
                                   replace(base, patience=3), progress=False)
    h, hs = full.history, stopped.history
    # Independent reference: the first epoch that is 3 past the running best of the full run.
    running = np.minimum.accumulate(h.val_loss)
    best_at = [int(np.argmax(h.val_loss[:k + 1] == running[k])) for k in range(len(running))]
    stop = next(k for k in range(len(running)) if k - best_at[k] >= 3)
    assert len(hs.val_loss) == stop + 1 < base.epochs
    assert hs.val_loss == h.val_loss[:stop + 1]  # same seed: the same epochs until the stop
    assert hs.best_epoch == best_at[stop]
    model = stopped.residual_model(NominalSettings(), VehicleParams(), "synthetic")
    z_err = model.w_scaler.apply(model.predict(xi[200:])) - model.w_scaler.apply(w[200:])
    assert (z_err**2).sum(axis=1).mean() == pytest.approx(hs.val_loss[hs.best_epoch], rel=1e-5)


def test_same_seed_gives_identical_weights_and_leaves_global_rng_alone():
    xi, w = synthetic_data(700, seed=2)
    config = TrainingConfig(hidden=(64, 64), epochs=2, batch_size=64, seed=11)
    state = torch.get_rng_state()
    a, b = (train_residual_model(xi[:600], w[:600], xi[600:], w[600:], config, progress=False)
            for _ in range(2))
    assert torch.equal(torch.get_rng_state(), state)
    # Exact equality: same seed, data and thread count must give bit-identical runs.
    for (Wa, ba), (Wb, bb) in zip(a.layers, b.layers, strict=True):
        np.testing.assert_array_equal(Wa, Wb)
        np.testing.assert_array_equal(ba, bb)
    assert a.history == b.history
    other = train_residual_model(xi[:600], w[:600], xi[600:], w[600:],
                                 TrainingConfig(hidden=(64, 64), epochs=2, batch_size=64, seed=12),
                                 progress=False)
    assert not np.array_equal(a.layers[0][0], other.layers[0][0])


def test_progress_bar_shows_train_and_validation_loss(capsys):
    xi, w = synthetic_data(100, seed=5)
    train_residual_model(xi[:80], w[:80], xi[80:], w[80:], TrainingConfig(hidden=(8,), epochs=2))
    err = capsys.readouterr().err
    assert "residual MLP" in err and "train=" in err and "val=" in err


def test_diverging_training_raises_numerical_error():
    xi, w = synthetic_data(300, seed=4)
    config = TrainingConfig(hidden=(16,), epochs=5, batch_size=16, lr=1e30)
    with pytest.raises(NumericalError, match="non-finite loss at epoch 0"):
        train_residual_model(xi[:200], w[:200], xi[200:], w[200:], config, progress=False)


def test_standardisation_uses_training_rows_only_and_layers_have_torch_orientation():
    xi, w = synthetic_data(300, seed=3)
    xi_val = xi[200:] + 100.0  # a shifted validation set must not move the statistics
    config = TrainingConfig(hidden=(8,), epochs=1)
    trained = train_residual_model(xi[:200], w[:200], xi_val, w[200:], config, progress=False)
    np.testing.assert_array_equal(trained.xi_scaler.mean, xi[:200].mean(axis=0))
    np.testing.assert_array_equal(trained.w_scaler.std, w[:200].std(axis=0))
    assert [W.shape for W, _ in trained.layers] == [(8, 7), (4, 8)]
    assert all(W.dtype == np.float32 and not W.flags.writeable for W, _ in trained.layers)


def test_constant_column_is_centred_not_amplified():
    x = np.column_stack([np.full(50, 0.85), np.linspace(0, 1, 50), np.zeros(50)])
    s = fit_standardiser(x, "x")
    np.testing.assert_array_equal(s.std[[0, 2]], [1.0, 1.0])
    np.testing.assert_allclose(s.apply(np.array([0.5, 0.5, 0.1]))[[0, 2]], [-0.35, 0.1],
                               rtol=0, atol=1e-15)  # exact up to one rounding


def test_residual_loss_is_eq_8():
    pred = torch.tensor([[1.0, 2.0, 0.0, 0.0], [0.0, 0.0, 0.0, 3.0]])
    # (1/B) sum_j ||w_j - w_hat_j||^2 by hand: (1 + 4 + 9) / 2
    assert residual_loss(pred, torch.zeros(2, 4)).item() == 7.0


@pytest.mark.parametrize(("field", "value"), [
    ("hidden", ()), ("hidden", (256, 0)), ("hidden", (256.0,)), ("lr", 0.0),
    ("lr", float("nan")), ("batch_size", 0), ("batch_size", True), ("epochs", 1.5),
    ("seed", -1),
])
def test_config_rejects_bad_field_naming_it(field, value):
    with pytest.raises(InvalidInputError, match=f"^{field}:"):
        TrainingConfig(**{field: value})


def test_config_defaults_are_table2():
    c = TrainingConfig()
    assert (c.hidden, c.lr, c.batch_size, c.epochs) == ((256, 256, 256), 1e-3, 256, 1000)


@pytest.mark.parametrize(("bad", "name"), [("xi_shape", "xi_train"), ("w_rows", "w_train"),
                                           ("nan", "xi_val")])
def test_training_rejects_bad_data_naming_the_array(bad, name):
    xi, w = synthetic_data(20, seed=0)
    xi_tr, w_tr, xi_val, w_val = xi[:15], w[:15], xi[15:].copy(), w[15:]
    if bad == "xi_shape":
        xi_tr = xi_tr[:, :6]
    elif bad == "w_rows":
        w_tr = w_tr[:-1]
    else:
        xi_val[0, 3] = np.nan
    with pytest.raises(InvalidInputError, match=f"^{name}:"):
        train_residual_model(xi_tr, w_tr, xi_val, w_val, TrainingConfig(epochs=1),
                             progress=False)
