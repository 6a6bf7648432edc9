r"""The EIF of ``alg:1`` (:mod:`jaxtvfc.estimator`) against the covariance-form Kalman filter,
Theorem 2, and the filter invariants (STYLE F26, F31, F32, D19).

* information-form predict / GPS update / relative update == covariance-form KF with one update
  per neighbour (``tests/reference/kalman_np.py``), on seeded random linear-Gaussian problems with
  random SPD Q, R and P, in 2-D and 3-D;
* the isotropic scalar path == the general path when Q, R, P0 are multiples of I, and the general
  path's covariance stays a multiple of I;
* Theorem 2 (appendix proof): with exact neighbours, :math:`E[\tilde x(k|k)] =
  \Phi(k|k)^{-1}\Phi(k|k-1)E[\tilde x(k|k-1)]` and :math:`V(k|k) \le V(k|k-1)`;
* information matrices symmetric PD; posterior no wider than prior; prediction no narrower.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtvfc import detector, estimator
from jaxtvfc.config import Config
from jaxtvfc.defaults import default_params
from tests.helpers import assert_tree_allclose, tol
from tests.reference import kalman_np as kf

STOCHASTIC_SAMPLES = 8  # seeded random problems per test (the compiles, not the samples, cost the time)
N_AGENTS = 4

predict = jax.jit(estimator.eif_predict, static_argnames="cfg")
update_gps = jax.jit(estimator.eif_update_gps, static_argnames="cfg")
update_rel = jax.jit(estimator.eif_update_relative, static_argnames="cfg")
covariance = jax.jit(estimator.covariance, static_argnames="cfg")


@functools.lru_cache(maxsize=None)
def _cfg(dim, isotropic):
    return Config(n_agents=N_AGENTS, dim=dim, edges=((0, 1), (1, 2), (2, 3)), isotropic_filter=isotropic)


def _params(cfg, rng, isotropic=False, dtype=jnp.float64):
    """Random estimator covariances spanning the paper's scales (1e-7) up to O(1)."""
    n = cfg.dim
    scale = 10.0 ** rng.uniform(-7, 0)
    if isotropic:
        mats = {k: rng.uniform(0.2, 5.0) * scale * np.eye(n) for k in ("Q", "R_gps", "R_rel", "P0")}
    else:
        mats = {
            k: kf.random_spd(rng, n, scale=rng.uniform(0.2, 5.0) * scale)
            for k in ("Q", "R_gps", "R_rel", "P0")
        }
    return default_params(cfg, dtype=dtype, **mats), scale


def _info_full(cfg, info):
    info = np.asarray(info)
    if cfg.isotropic_filter:
        return info[:, None, None] * np.eye(cfg.dim)[None]
    return info


@pytest.mark.parametrize("dim", [2, 3])
def test_eif_equals_covariance_kalman_filter(dim):
    """Several predict / GPS / relative steps, information form vs covariance form (Joseph)."""
    cfg = _cfg(dim, False)
    rng = np.random.default_rng(100 + dim)
    for _ in range(STOCHASTIC_SAMPLES):
        params, scale = _params(cfg, rng)
        p = {k: np.asarray(v) for k, v in params._asdict().items()}
        x = rng.standard_normal((N_AGENTS, dim))
        P = np.stack([p["P0"]] * N_AGENTS)
        pos = jnp.asarray(x)
        info = estimator.init_eif(cfg, params).info_matrix
        for step in range(6):
            dt = float(rng.uniform(0.005, 0.05))
            v = rng.standard_normal((N_AGENTS, dim))
            # Covariance form, agent by agent.
            x_pred, P_pred = zip(*(kf.kf_predict(x[i], P[i], v[i], dt, p["Q"]) for i in range(N_AGENTS)))
            x_pred, P_pred = np.stack(x_pred), np.stack(P_pred)
            pos, info = predict(cfg, params, pos, info, jnp.asarray(v), jnp.asarray(dt))
            if step % 2 == 0:  # GPS update
                gps = x_pred + np.sqrt(scale) * rng.standard_normal((N_AGENTS, dim))
                post = [kf.kf_update_gps(x_pred[i], P_pred[i], gps[i], p["R_gps"]) for i in range(N_AGENTS)]
                pos, info = update_gps(cfg, params, pos, info, jnp.asarray(gps))
            else:  # relative updates, 1..3 neighbours per agent, one KF update each
                n_nbr = rng.integers(1, 4, size=N_AGENTS)
                post, pseudo = [], np.zeros((N_AGENTS, dim))
                for i in range(N_AGENTS):
                    h_j = [rng.standard_normal(dim) for _ in range(n_nbr[i])]
                    s_ij = [hj - x_pred[i] + np.sqrt(scale) * rng.standard_normal(dim) for hj in h_j]
                    post.append(kf.kf_update_relative(x_pred[i], P_pred[i], s_ij, h_j, p["R_rel"]))
                    pseudo[i] = sum(hj - s for hj, s in zip(h_j, s_ij))
                pos, info = update_rel(
                    cfg, params, pos, info, jnp.asarray(pseudo), jnp.asarray(n_nbr, jnp.float64)
                )
            x, P = np.stack([a for a, _ in post]), np.stack([b for _, b in post])
            t = tol(np.float64)
            np.testing.assert_allclose(np.asarray(pos), x, rtol=t["rtol"], atol=t["rtol"] * np.sqrt(scale))
            np.testing.assert_allclose(
                np.asarray(covariance(cfg, info)), P, rtol=t["rtol"], atol=t["rtol"] * scale
            )


@pytest.mark.parametrize("dim", [2, 3])
def test_isotropic_path_equals_general_path(dim):
    r"""With Q, R, P0 multiples of I the general path stays isotropic and equals the scalar path.

    Induction: if :math:`P = pI` then :math:`P^- = (p + \Delta t^2 q)I`, :math:`\Phi^+ = \Phi^- +
    m/r\,I` (m = 1 for GPS, :math:`n_i` for relative updates), and the gain is a scalar times I, so
    every covariance stays a multiple of I and the scalar recursion is exact. Checked numerically:
    off-diagonals of the general information matrix vanish, diagonals agree with the scalar one.
    """
    cfg_iso, cfg_gen = _cfg(dim, True), _cfg(dim, False)
    rng = np.random.default_rng(200 + dim)
    kl = jax.jit(detector.kl_gaussian, static_argnames="cfg")
    for _ in range(STOCHASTIC_SAMPLES):
        params, scale = _params(cfg_iso, rng, isotropic=True)
        pos_i = pos_g = jnp.asarray(rng.standard_normal((N_AGENTS, dim)))
        info_i = estimator.init_eif(cfg_iso, params).info_matrix
        info_g = estimator.init_eif(cfg_gen, params).info_matrix
        assert info_i.shape == (N_AGENTS,) and info_g.shape == (N_AGENTS, dim, dim)
        for step in range(8):
            v = jnp.asarray(rng.standard_normal((N_AGENTS, dim)))
            dt = jnp.asarray(rng.uniform(0.005, 0.05))
            pred_i = predict(cfg_iso, params, pos_i, info_i, v, dt)
            pred_g = predict(cfg_gen, params, pos_g, info_g, v, dt)
            z = pred_i[0] + np.sqrt(scale) * jnp.asarray(rng.standard_normal((N_AGENTS, dim)))
            if step % 2 == 0:
                post_i = update_gps(cfg_iso, params, *pred_i, z)
                post_g = update_gps(cfg_gen, params, *pred_g, z)
                assert_tree_allclose(
                    kl(cfg_iso, *pred_i, *post_i), kl(cfg_gen, *pred_g, *post_g), atol=1e-9, name="kl"
                )
            else:
                n_nbr = jnp.asarray(rng.integers(1, 4, size=N_AGENTS), jnp.float64)
                post_i = update_rel(cfg_iso, params, *pred_i, n_nbr[:, None] * z, n_nbr)
                post_g = update_rel(cfg_gen, params, *pred_g, n_nbr[:, None] * z, n_nbr)
            for (p_i, f_i), (p_g, f_g) in ((pred_i, pred_g), (post_i, post_g)):
                f_g = np.asarray(f_g)
                off = f_g - np.einsum("aii->ai", f_g)[..., None] * np.eye(dim)
                assert np.all(np.abs(off) <= 1e-12 * np.abs(f_g).max()), "general path left isotropy"
                assert_tree_allclose((p_i, _info_full(cfg_iso, f_i)), (p_g, f_g), name="iso vs general")
            (pos_i, info_i), (pos_g, info_g) = post_i, post_g


@pytest.mark.parametrize("dim", [2, 3])
def test_theorem2_relative_update_decreases_quadratic(dim):
    r"""Theorem 2 as in its proof: exact neighbours (:math:`\tilde x_j = 0`), zero-mean noise taken
    in expectation. Then :math:`E\tilde x(k|k) = \Phi(k|k)^{-1}\Phi(k|k-1)E\tilde x(k|k-1)`
    (``eq:est_err_exp``), the Woodbury form of the decrease holds, and
    :math:`V(k|k) \le V(k|k-1)` after every one of the per-neighbour updates."""
    cfg = _cfg(dim, False)
    rng = np.random.default_rng(300 + dim)
    for _ in range(STOCHASTIC_SAMPLES):
        params, scale = _params(cfg, rng)
        R = np.asarray(params.R_rel)
        Phi_prior = np.stack([np.linalg.inv(kf.random_spd(rng, dim, scale=scale)) for _ in range(N_AGENTS)])
        x_true = rng.standard_normal((N_AGENTS, dim))
        e_prior = np.sqrt(scale) * rng.standard_normal((N_AGENTS, dim))  # E[x~(k|k-1)]
        x_pred = x_true - e_prior
        n_nbr = rng.integers(1, 4, size=N_AGENTS)
        # Neighbours on their desired positions: E[s_ij] = h_j - x_i, so E[h_j - s_ij] = x_i.
        pos, info = jnp.asarray(x_pred), jnp.asarray(Phi_prior)
        V_prev = np.einsum("ai,aij,aj->a", e_prior, Phi_prior, e_prior)
        for m in range(int(n_nbr.max())):  # one neighbour at a time
            live = (m < n_nbr).astype(float)
            pos_new, info_new = update_rel(
                cfg, params, pos, info, jnp.asarray(live[:, None] * x_true), jnp.asarray(live)
            )
            e_old = x_true - np.asarray(pos)
            e_new = x_true - np.asarray(pos_new)
            Phi_old, Phi_new = np.asarray(info), np.asarray(info_new)
            V_new = np.einsum("ai,aij,aj->a", e_new, Phi_new, e_new)
            for i in range(N_AGENTS):
                if not live[i]:  # no neighbour left: untouched
                    np.testing.assert_array_equal(e_new[i], e_old[i])
                    continue
                # eq:est_err_exp
                np.testing.assert_allclose(
                    e_new[i],
                    np.linalg.solve(Phi_new[i], Phi_old[i] @ e_old[i]),
                    rtol=1e-8,
                    atol=1e-9 * np.sqrt(scale),
                )
                # Woodbury (eq:woodbury): V(k|k) = V(k|k-1) - e^T Phi [Phi + Phi R Phi]^-1 Phi e.
                w = Phi_old[i] @ e_old[i]
                drop = w @ np.linalg.solve(Phi_old[i] + Phi_old[i] @ R @ Phi_old[i], w)
                np.testing.assert_allclose(V_new[i], V_prev[i] - drop, rtol=1e-8, atol=1e-12 * V_prev[i])
                assert drop > 0 and V_new[i] < V_prev[i], "V(k|k) did not decrease"
            V_prev = np.where(live > 0, V_new, V_prev)
            pos, info = pos_new, info_new
        # The sequence of single-neighbour updates equals the batch form with n_i.
        pos_b, info_b = update_rel(
            cfg,
            params,
            jnp.asarray(x_pred),
            jnp.asarray(Phi_prior),
            jnp.asarray(n_nbr[:, None] * x_true),
            jnp.asarray(n_nbr, jnp.float64),
        )
        assert_tree_allclose(
            (pos_b, info_b), (pos, info), rtol=1e-9, atol=1e-9 * np.sqrt(scale), name="batch"
        )


@pytest.mark.parametrize("isotropic", [True, False])
@pytest.mark.parametrize("dim", [2, 3])
def test_information_matrix_spd_and_posterior_no_wider(dim, isotropic):
    """Every update keeps Phi symmetric PD; updates shrink P (Loewner order), prediction widens it."""
    cfg = _cfg(dim, isotropic)
    rng = np.random.default_rng(400 + dim + 10 * isotropic)

    def spd_check(info, what):
        F = _info_full(cfg, info)
        np.testing.assert_array_equal(F, np.swapaxes(F, -1, -2), err_msg=f"{what}: not symmetric")
        assert np.all(np.linalg.eigvalsh(F) > 0), f"{what}: not positive definite"
        return np.linalg.inv(F)

    def no_wider(P_small, P_big, what):
        gap = np.linalg.eigvalsh(P_big - P_small)
        assert np.all(gap >= -1e-10 * np.abs(P_big).max()), f"{what}: {gap}"

    for _ in range(STOCHASTIC_SAMPLES):
        params, scale = _params(cfg, rng, isotropic=isotropic)
        state = estimator.init_eif(cfg, params)
        pos, info = state.position, state.info_matrix
        P = spd_check(info, "init")
        for step in range(6):
            v = jnp.asarray(rng.standard_normal((N_AGENTS, dim)))
            pos, info = predict(cfg, params, pos, info, v, jnp.asarray(0.01))
            P_pred = spd_check(info, "predict")
            no_wider(P, P_pred, "prediction narrower than the previous posterior")
            z = pos + jnp.asarray(np.sqrt(scale) * rng.standard_normal((N_AGENTS, dim)))
            if step % 2:
                pos, info = update_gps(cfg, params, pos, info, z)
            else:
                n_nbr = jnp.asarray(rng.integers(1, 4, size=N_AGENTS), jnp.float64)
                pos, info = update_rel(cfg, params, pos, info, n_nbr[:, None] * z, n_nbr)
            P = spd_check(info, "update")
            no_wider(P, P_pred, "posterior wider than prior")
            assert np.all(np.linalg.eigvalsh(P_pred - P).max(axis=-1) > 0), "update added no information"


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_estimator_functions_preserve_dtype(dtype):
    """STYLE D19: init_eif, eif_predict, eif_update_gps, eif_update_relative, covariance (and the
    detector's kl_gaussian on their output), isotropic and general filter in one jitted program
    (one compile per dtype)."""
    cfgs = (_cfg(3, True), _cfg(3, False))
    rng = np.random.default_rng(7)
    params, _ = _params(cfgs[0], rng, isotropic=True, dtype=dtype)  # multiples of I: valid for both
    arr = lambda a: jnp.asarray(a, dtype)  # noqa: E731

    @jax.jit
    def chain(params, v, z, pseudo, n_nbr, dt):
        outs = []
        for cfg in cfgs:
            st = estimator.init_eif(cfg, params)
            pred = estimator.eif_predict(cfg, params, st.position, st.info_matrix, v, dt)
            gps = estimator.eif_update_gps(cfg, params, *pred, z)
            rel = estimator.eif_update_relative(cfg, params, *pred, pseudo, n_nbr)
            d = detector.kl_gaussian(cfg, *pred, *gps)
            outs.append((st, pred, gps, rel, d, estimator.covariance(cfg, gps[1])))
        return outs

    out = chain(
        params,
        arr(rng.standard_normal((N_AGENTS, 3))),
        arr(rng.standard_normal((N_AGENTS, 3))),
        arr(rng.standard_normal((N_AGENTS, 3))),
        arr([1.0, 2.0, 2.0, 1.0]),
        arr(0.01),
    )
    for cfg, tree in zip(cfgs, out):
        leaves = jax.tree_util.tree_leaves(tree)
        assert len(leaves) == 11
        for leaf in leaves:
            assert leaf.dtype == dtype, f"isotropic={cfg.isotropic_filter}"
            assert np.all(np.isfinite(np.asarray(leaf))), f"isotropic={cfg.isotropic_filter}"
    # the two paths agree (isotropic inputs), to the dtype's accuracy
    np.testing.assert_allclose(np.asarray(out[0][2][0]), np.asarray(out[1][2][0]), **tol(dtype))
    np.testing.assert_allclose(np.asarray(out[0][4]), np.asarray(out[1][4]), rtol=tol(dtype)["rtol"] * 10, atol=1e-6)
