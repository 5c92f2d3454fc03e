"""The LQR ancillary gain of Eq. (12)."""

from __future__ import annotations

import numpy as np
import scipy.linalg

from tubempc.errors import NumericalError


def dlqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray
         ) -> tuple[np.ndarray, np.ndarray]:
    """K (m, n) and P (n, n): P solves the DARE, K = -(R + B'PB)^{-1} B'PA (Eq. 12), so that
    A_K = A + B K is Schur stable; raises `NumericalError` if it is not."""
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    rho = max(abs(np.linalg.eigvals(A + B @ K)))
    if not rho < 1.0:
        raise NumericalError(f"LQR closed loop is not Schur stable (spectral radius {rho:.4f})")
    return K, P
