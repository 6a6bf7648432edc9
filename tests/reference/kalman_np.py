r"""Plain NumPy covariance-form Kalman filter and Gaussian KL divergence (STYLE F25-F26). No JAX.

These are the textbook forms the information-form EIF of :mod:`jaxtvfc.estimator` must agree
with. Everything is written for one agent with full ``(n, n)`` matrices and ``np.linalg``:

* predict (``eq:motion_model``, ``eq:P_predict`` with :math:`F = I`, :math:`G = \Delta t I`):
  :math:`x^- = x + v\Delta t`, :math:`P^- = P + \Delta t^2 Q`;
* linear update :math:`z = Hx + \omega`, :math:`\omega\sim\mathcal N(0, R)`:
  :math:`S = HPH^T + R`, :math:`K = PH^TS^{-1}`, :math:`x^+ = x + K(z - Hx)`,
  :math:`P^+ = (I - KH)P(I - KH)^T + KRK^T` (Joseph form);
* GPS: :math:`H = I`, :math:`z = s^{GPS}`; one relative measurement of neighbour j
  (``eq:update_r`` with the neighbour's *desired* position): :math:`s_{ij} = h_j - x_i + \omega`,
  i.e. :math:`z = s_{ij} - h_j`, :math:`H = -I`; several neighbours are applied one after another.
* :math:`D(\mathcal N_p\|\mathcal N_q) = \tfrac12[(\mu_q-\mu_p)^T\Sigma_q^{-1}(\mu_q-\mu_p)
  + \mathrm{tr}(\Sigma_q^{-1}\Sigma_p) - n + \ln(\det\Sigma_q/\det\Sigma_p)]`.
  (``kl_gaussian_cov``: defined in the closed-loop reference :mod:`tests.reference.closed_loop_np`
  and imported here.)
"""

from __future__ import annotations

import numpy as np

from tests.reference.closed_loop_np import kl_gaussian_cov  # noqa: F401 (one textbook KL)


def kf_predict(x, P, v, dt, Q):
    """Covariance-form prediction of the position-only motion model."""
    x = np.asarray(x, dtype=np.float64)
    P = np.asarray(P, dtype=np.float64)
    return x + np.asarray(v) * dt, P + dt * dt * np.asarray(Q)


def kf_update(x, P, z, H, R):
    """Covariance-form linear update (Joseph form). Returns ``(x_post, P_post)``."""
    n = x.shape[0]
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    x_post = x + K @ (z - H @ x)
    A = np.eye(n) - K @ H
    P_post = A @ P @ A.T + K @ R @ K.T
    return x_post, 0.5 * (P_post + P_post.T)


def kf_update_gps(x, P, gps, R):
    """GPS update, :math:`H = I`."""
    n = x.shape[0]
    return kf_update(x, P, np.asarray(gps, dtype=np.float64), np.eye(n), np.asarray(R))


def kf_update_relative(x, P, rel_list, h_nbr_list, R):
    """Sequential relative updates, one per neighbour: :math:`z = s_{ij} - h_j`, :math:`H = -I`."""
    n = x.shape[0]
    for s_ij, h_j in zip(rel_list, h_nbr_list):
        x, P = kf_update(x, P, np.asarray(s_ij) - np.asarray(h_j), -np.eye(n), np.asarray(R))
    return x, P


def random_spd(rng, n, scale=1.0, cond=10.0):
    """A random symmetric positive-definite matrix with eigenvalues in ``scale * [1/cond, 1]``."""
    A = rng.standard_normal((n, n))
    U, _ = np.linalg.qr(A)
    eig = scale * np.exp(rng.uniform(np.log(1.0 / cond), 0.0, size=n))
    M = U @ np.diag(eig) @ U.T
    return 0.5 * (M + M.T)
