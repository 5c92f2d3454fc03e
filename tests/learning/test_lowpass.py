"""Low-pass filter, Eq. (9): closed-form step response, scipy's lfilter, alpha checks."""

import numpy as np
import pytest
import scipy.signal

from tubempc.errors import InvalidInputError
from tubempc.learning import DEFAULT_ALPHA, lowpass_sequence, lowpass_step


@pytest.mark.parametrize("alpha", [0.0, 0.5, DEFAULT_ALPHA])
def test_step_response_from_rest_is_closed_form(alpha):
    c = np.array([1.0, -2.0, 1e-3, 0.5])
    out = lowpass_sequence(np.tile(c, (60, 1)), alpha)
    k = np.arange(60)[:, None]
    # Independent check: w_f(k) = (1 - alpha^(k+1)) c; geometric sum, rounding only (1e-14).
    np.testing.assert_allclose(out, (1 - alpha ** (k + 1)) * c, rtol=1e-14, atol=1e-15)


def test_sequence_equals_scipy_lfilter_with_initial_state():
    rng = np.random.default_rng(0)
    w_hat, initial, alpha = rng.normal(size=(200, 4)), rng.normal(size=4), 0.9
    # Independent check: IIR b = [1 - alpha], a = [1, -alpha]; state before k = 0 is
    # w_f(-1) = initial, i.e. lfilter's zi = alpha * initial. Rounding only: 1e-12.
    expected, _ = scipy.signal.lfilter([1 - alpha], [1, -alpha], w_hat, axis=0,
                                       zi=alpha * initial[None, :])
    np.testing.assert_allclose(lowpass_sequence(w_hat, alpha, initial), expected,
                               rtol=0, atol=1e-12)


def test_starting_from_the_first_sample_has_no_transient():
    c = np.array([0.1, 0.2, 0.3, 0.4])
    w_hat = np.tile(c, (5, 1))
    # alpha c + (1 - alpha) c = c up to one rounding
    np.testing.assert_allclose(lowpass_sequence(w_hat, initial=w_hat[0]), w_hat, rtol=1e-15)


def test_step_is_eq_9():
    prev, new = np.array([1.0, 2.0, 3.0, 4.0]), np.array([0.0, 0.0, 10.0, 4.0])
    # By hand with alpha = 0.9: 0.9 prev + 0.1 new
    np.testing.assert_allclose(lowpass_step(prev, new), [0.9, 1.8, 3.7, 4.0], rtol=1e-15)


@pytest.mark.parametrize("alpha", [1.0, -0.1, float("nan"), True])
def test_alpha_outside_zero_one_is_refused(alpha):
    with pytest.raises(InvalidInputError, match="^alpha:"):
        lowpass_step(np.zeros(4), np.zeros(4), alpha)
    with pytest.raises(InvalidInputError, match="^alpha:"):
        lowpass_sequence(np.zeros((3, 4)), alpha)


def test_shape_mismatch_is_refused():
    with pytest.raises(InvalidInputError, match="^new:"):
        lowpass_step(np.zeros(4), np.zeros(3))
    with pytest.raises(InvalidInputError, match="^initial:"):
        lowpass_sequence(np.zeros((3, 4)), initial=np.zeros(3))
