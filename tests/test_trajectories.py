"""Desired motion (``jaxtvfc.trajectories``): exact derivatives, the paper's formulas, C2 blends, shapes.

The derivatives of :func:`trajectories.desired` come from nested ``jax.jvp``; here they are checked
against central finite differences in float64, for every trajectory family and for formation
keyframe transitions (including times inside a transition window) and the experiments' z-wave.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxtvfc import graph, trajectories
from jaxtvfc.config import Config, Params, Trajectory
from jaxtvfc.defaults import default_params
from jaxtvfc.errors import ScenarioError

# Central differences in float64: step^2 * |h'''| + eps/step is ~1e-9 for these curves.
FD_STEP = 1e-5
FD_RTOL = 1e-6
FD_ATOL = 1e-7


def _cfg(n_agents=6, dim=2, trajectory="lemniscate") -> Config:
    return Config(n_agents=n_agents, dim=dim, edges=graph.ring(n_agents), trajectory=trajectory)


def _scenario2_params(cfg: Config, **kw) -> Params:
    """Scenario 2's 3-D lemniscate (sec. "Scenario 2: Time-Varying Formation and Global Trajectory")."""
    return default_params(
        cfg,
        traj_amplitude=[1.3, -1.2, 0.2],
        traj_center=[0.0, 0.0, 0.7],
        traj_omega=2 * np.pi / 15.0,
        **kw,
    )


def _three_keyframes(N: int, dim: int) -> dict:
    """Hexagon -> rectangle -> triangle, with transition windows [4, 7] and [11, 12.5] s."""
    offs = np.stack(
        [trajectories.shape_offsets(s, N, dim, 1.2) for s in ("hexagon", "rectangle", "triangle")]
    )
    return dict(formation_offsets=offs, formation_times=np.array([[0.0, 4.0], [7.0, 11.0], [12.5, 1e9]]))


def _cases():
    """(id, cfg, params, times) for every family, keyframe transitions and the z-wave."""
    out = []
    cfg = _cfg()
    out.append(("lemniscate-2d", cfg, default_params(cfg), [0.0, 1.3, 7.5, 14.2, 29.9]))
    cfg = _cfg(dim=3)
    out.append(("lemniscate-3d-scenario2", cfg, _scenario2_params(cfg), [0.0, 2.2, 9.1, 40.0]))
    cfg = _cfg(dim=3, trajectory="stationary")
    out.append(("stationary", cfg, default_params(cfg, traj_center=[0.0, 0.0, 0.9]), [0.0, 3.3]))
    cfg = _cfg(trajectory="circle")
    out.append(
        (
            "circle",
            cfg,
            default_params(cfg, traj_center=[1.0, -2.0], traj_amplitude=[2.0, 0.5], traj_omega=0.7),
            [0.0, 1.1, 5.0],
        )
    )
    cfg = _cfg(dim=3, trajectory="keyframes")
    wp = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 0.5], [-1.0, 3.0, 1.0], [-1.5, 0.0, 0.2]])
    out.append(
        (
            "keyframes",
            cfg,
            default_params(cfg, traj_waypoints=wp, traj_times=[1.0, 3.0, 6.0, 6.5]),
            [0.5, 1.4, 2.0, 2.9, 4.5, 6.2, 7.0],
        )
    )
    cfg = _cfg()
    # Inside both transition windows, at their midpoints, and in the holds.
    out.append(
        (
            "formation-keyframes",
            cfg,
            default_params(cfg, **_three_keyframes(6, 2)),
            [2.0, 4.3, 5.5, 6.9, 9.0, 11.2, 11.75, 12.4, 14.0],
        )
    )
    cfg = _cfg(dim=3)
    out.append(
        (
            "formation-z-wave-3d",
            cfg,
            _scenario2_params(cfg, z_wave_amp=0.15, z_wave_omega=0.05 * np.pi, **_three_keyframes(6, 3)),
            [0.0, 4.7, 8.0, 11.9, 30.0],
        )
    )
    return out


CASES = _cases()


@pytest.mark.parametrize("name,cfg,params,times", CASES, ids=[c[0] for c in CASES])
def test_desired_derivatives_match_central_differences(name, cfg, params, times):
    del name
    desired = jax.jit(lambda t: trajectories.desired(cfg, params, t))
    for t in times:
        h, hd, hdd = (np.asarray(a) for a in desired(jnp.float64(t)))
        hp, hdp, _ = (np.asarray(a) for a in desired(jnp.float64(t + FD_STEP)))
        hm, hdm, _ = (np.asarray(a) for a in desired(jnp.float64(t - FD_STEP)))
        assert h.shape == (cfg.n_agents, cfg.dim) and h.dtype == np.float64
        np.testing.assert_allclose(
            hd, (hp - hm) / (2 * FD_STEP), rtol=FD_RTOL, atol=FD_ATOL, err_msg=f"t={t}"
        )
        np.testing.assert_allclose(
            hdd, (hdp - hdm) / (2 * FD_STEP), rtol=FD_RTOL, atol=FD_ATOL, err_msg=f"t={t}"
        )
        # Second derivative also against the second difference of the position itself.
        e = 1e-3
        h2p = np.asarray(desired(jnp.float64(t + e))[0])
        h2m = np.asarray(desired(jnp.float64(t - e))[0])
        np.testing.assert_allclose(hdd, (h2p - 2 * h + h2m) / e**2, rtol=1e-4, atol=1e-5, err_msg=f"t={t}")


def test_derivatives_nonzero_inside_transition_window():
    """Inside a formation transition the offsets really move (the test above is not vacuous)."""
    cfg = _cfg(trajectory="stationary")
    p = default_params(cfg, traj_center=[0.0, 0.0], **_three_keyframes(6, 2))
    desired = jax.jit(lambda t: trajectories.desired(cfg, p, t))
    _, hd_hold, hdd_hold = desired(2.0)
    h_mid, hd_mid, hdd_mid = desired(5.5)
    np.testing.assert_array_equal(np.asarray(hd_hold), 0.0)
    np.testing.assert_array_equal(np.asarray(hdd_hold), 0.0)
    assert np.max(np.abs(np.asarray(hd_mid))) > 0.1
    # Midpoint of the blend: position halfway between keyframes, speed 15/8 * distance / window.
    off = p.formation_offsets
    np.testing.assert_allclose(h_mid, 0.5 * np.asarray(off[0] + off[1]), atol=1e-12)
    np.testing.assert_allclose(np.asarray(hd_mid), 1.875 * np.asarray(off[1] - off[0]) / 3.0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(hdd_mid), 0.0, atol=1e-12)


def test_formation_blend_is_c2_at_window_edges():
    """Position, velocity and acceleration are continuous where a transition starts and ends."""
    cfg = _cfg(trajectory="stationary")
    p = default_params(cfg, traj_center=[0.0, 0.0], **_three_keyframes(6, 2))
    desired = jax.jit(lambda t: trajectories.desired(cfg, p, t))
    for edge in (4.0, 7.0, 11.0, 12.5):
        left = desired(jnp.float64(edge - 1e-7))
        right = desired(jnp.float64(edge + 1e-7))
        for a, b in zip(left, right):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)
        # Velocity and acceleration vanish at the window edges (the keyframe is held there).
        np.testing.assert_allclose(np.asarray(right[1]), 0.0, atol=1e-5)
        np.testing.assert_allclose(np.asarray(right[2]), 0.0, atol=1e-4)


def test_smoothstep_is_quintic_and_c2():
    d1 = jax.grad(trajectories.smoothstep)
    d2 = jax.grad(d1)
    inner = np.array([0.1, 0.3, 0.5, 0.77, 0.9])
    ends = np.array([-1e-6, 0.0, 1e-6, 1 - 1e-6, 1.0, 1 + 1e-6, -3.0, 4.0])
    s = jnp.asarray(np.concatenate([inner, ends]))
    value, first, second = (
        np.asarray(a) for a in jax.jit(jax.vmap(lambda x: (trajectories.smoothstep(x), d1(x), d2(x))))(s)
    )
    k = len(inner)
    np.testing.assert_allclose(value[:k], 6 * inner**5 - 15 * inner**4 + 10 * inner**3, rtol=1e-14)
    np.testing.assert_allclose(first[:k], 30 * inner**2 * (1 - inner) ** 2, rtol=1e-12)
    np.testing.assert_allclose(second[:k], 60 * inner * (1 - inner) * (1 - 2 * inner), rtol=1e-12, atol=1e-14)
    # Clamped outside [0, 1]; value and first two derivatives continuous at both ends.
    np.testing.assert_allclose(value[k:], [0, 0, 0, 1, 1, 1, 0, 1], atol=1e-15)
    np.testing.assert_allclose(first[k:], 0.0, atol=1e-9)
    np.testing.assert_allclose(second[k:], 0.0, atol=1e-4)


def test_lemniscate_2d_is_the_simulation_sections_formula():
    """h^d(t) = [-5 sin(2pi t/15)/(2(cos(2pi t/15)-3)), -12 cos(pi t/15)/(5(cos(2pi t/15)-3))]."""
    cfg = _cfg()
    p = default_params(cfg)
    t = np.linspace(0.0, 45.0, 91)
    got = np.asarray(jax.jit(jax.vmap(lambda s: trajectories.center_position(cfg, p, s)))(jnp.asarray(t)))
    c = np.cos(2 * np.pi * t / 15) - 3
    want = np.stack(
        [-5 * np.sin(2 * np.pi * t / 15) / (2 * c), -12 * np.cos(np.pi * t / 15) / (5 * c)], axis=1
    )
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-14)


def test_lemniscate_3d_is_scenario_2s_formula():
    """h^d = [1.3 sin(2pi t/15)/(cos-3), -1.2 cos(pi t/15)/(cos-3), 0.2 cos(2pi t/15) + 0.7]."""
    cfg = _cfg(dim=3)
    p = _scenario2_params(cfg)
    t = np.linspace(0.0, 45.0, 91)
    got = np.asarray(jax.jit(jax.vmap(lambda s: trajectories.center_position(cfg, p, s)))(jnp.asarray(t)))
    w = 2 * np.pi * t / 15
    c = np.cos(w) - 3
    want = np.stack([1.3 * np.sin(w) / c, -1.2 * np.cos(np.pi * t / 15) / c, 0.2 * np.cos(w) + 0.7], axis=1)
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-14)


def test_stationary_and_circle_formulas():
    cfg = _cfg(dim=3, trajectory="stationary")
    p = default_params(cfg, traj_center=[0.0, 0.0, 0.9])
    np.testing.assert_array_equal(np.asarray(trajectories.center_position(cfg, p, 12.3)), [0.0, 0.0, 0.9])
    cfg = _cfg(dim=3, trajectory="circle")
    p = default_params(cfg, traj_center=[1.0, 2.0, 3.0], traj_amplitude=[2.0, 0.5, 7.0], traj_omega=0.7)
    t = 2.1
    np.testing.assert_allclose(
        np.asarray(trajectories.center_position(cfg, p, t)),
        [1.0 + 2.0 * np.cos(0.7 * t), 2.0 + 0.5 * np.sin(0.7 * t), 3.0],
        rtol=1e-14,
    )


def test_keyframe_trajectory_hits_waypoints_and_holds():
    cfg = _cfg(trajectory="keyframes")
    wp = np.array([[0.0, 0.0], [1.0, 2.0], [-1.0, 3.0]])
    p = default_params(cfg, traj_waypoints=wp, traj_times=[1.0, 3.0, 6.0])
    for t, want in ((0.0, wp[0]), (1.0, wp[0]), (3.0, wp[1]), (6.0, wp[2]), (9.0, wp[2])):
        np.testing.assert_allclose(np.asarray(trajectories.center_position(cfg, p, t)), want, atol=1e-14)


def test_z_wave_offsets_literal():
    """Experiments: hbar_iz(t) = 0.15 sin(0.05 pi t + i pi), i = 1..N, on top of the keyframes."""
    cfg = _cfg(dim=3)
    p = _scenario2_params(cfg, z_wave_amp=0.15, z_wave_omega=0.05 * np.pi)
    for t in (0.0, 3.0, 17.5):
        off = np.asarray(trajectories.formation_offset(cfg, p, t))
        i = np.arange(1, 7)
        np.testing.assert_allclose(off[:, 2], 0.15 * np.sin(0.05 * np.pi * t + i * np.pi), atol=1e-15)
        np.testing.assert_allclose(off[:, :2], np.asarray(p.formation_offsets[0, :, :2]), atol=1e-15)
    # In 2-D there is no vertical axis: the wave is ignored.
    cfg2 = _cfg(dim=2)
    p2 = default_params(cfg2, z_wave_amp=0.15, z_wave_omega=0.05 * np.pi)
    np.testing.assert_array_equal(
        np.asarray(trajectories.formation_offset(cfg2, p2, 3.0)), np.asarray(p2.formation_offsets[0])
    )


# --- shapes ---------------------------------------------------------------------------------------------


def _as_set(points, decimals=9):
    return sorted(tuple(np.round(np.asarray(r, dtype=float), decimals) + 0.0) for r in points)


def test_hexagon_is_regular():
    size = 1.7
    pts = np.asarray(trajectories.shape_offsets("hexagon", 6, 2, size))
    np.testing.assert_allclose(pts.mean(axis=0), 0.0, atol=1e-14)
    np.testing.assert_allclose(np.linalg.norm(pts, axis=1), size, rtol=1e-14)
    side = np.linalg.norm(pts - np.roll(pts, -1, axis=0), axis=1)
    np.testing.assert_allclose(side, size, rtol=1e-13)  # regular hexagon: side = circumradius
    ang = np.unwrap(np.arctan2(pts[:, 1], pts[:, 0]))
    np.testing.assert_allclose(np.diff(ang), np.pi / 3, rtol=1e-13)


def test_rectangle_n6_corners_and_long_side_midpoints():
    s = 0.8
    pts = trajectories.shape_offsets("rectangle", 6, 2, s)
    want = s * np.array([[-1, 0.5], [0, 0.5], [1, 0.5], [1, -0.5], [0, -0.5], [-1, -0.5]])
    assert _as_set(pts) == _as_set(want)
    np.testing.assert_allclose(np.asarray(pts).mean(axis=0), 0.0, atol=1e-14)


def test_triangle_n6_vertices_and_midpoints():
    s = 1.3
    pts = np.asarray(trajectories.shape_offsets("triangle", 6, 2, s))
    ang = np.pi / 2 + 2 * np.pi * np.arange(3) / 3
    verts = s * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    mids = 0.5 * (verts + np.roll(verts, -1, axis=0))
    assert _as_set(pts) == _as_set(np.concatenate([verts, mids]))
    np.testing.assert_allclose(pts.mean(axis=0), 0.0, atol=1e-14)
    # Equilateral: the three vertices are pairwise 'sqrt(3) * size' apart.
    d = [np.linalg.norm(a - b) for a, b in itertools.combinations(verts, 2)]
    np.testing.assert_allclose(d, np.sqrt(3) * s, rtol=1e-13)


def test_line_and_3d_shapes_are_centred_planar():
    pts = np.asarray(trajectories.shape_offsets("line", 5, 3, 2.0))
    np.testing.assert_allclose(pts[:, 0], np.linspace(-2.0, 2.0, 5), atol=1e-14)
    np.testing.assert_array_equal(pts[:, 1:], 0.0)
    for name in trajectories.SHAPES:
        p3 = np.asarray(trajectories.shape_offsets(name, 6, 3, 1.0))
        assert p3.shape == (6, 3)
        np.testing.assert_array_equal(p3[:, 2], 0.0)
        np.testing.assert_allclose(p3.mean(axis=0), 0.0, atol=1e-14)
        assert len(_as_set(p3)) == 6, f"{name}: agents must not coincide"


def test_unknown_shape_raises():
    with pytest.raises(ScenarioError, match="unknown shape 'blob'") as info:
        trajectories.shape_offsets("blob", 6, 2)
    assert info.value.field == "formation.shape"


# --- gradients w.r.t. the Params numbers (STYLE F28) ---------------------------------------------------


def test_check_grads_desired_wrt_params():
    cfg = _cfg(dim=3)
    base = _scenario2_params(cfg, z_wave_amp=0.15, z_wave_omega=0.05 * np.pi, **_three_keyframes(6, 3))

    def f(amplitude, center, omega, offsets, z_amp, z_omega):
        p = base._replace(
            traj_amplitude=amplitude,
            traj_center=center,
            traj_omega=omega,
            formation_offsets=offsets,
            z_wave_amp=z_amp,
            z_wave_omega=z_omega,
        )
        h, hd, hdd = trajectories.desired(cfg, p, jnp.float64(5.5))  # inside a transition window
        return jnp.concatenate([h.ravel(), hd.ravel(), hdd.ravel()])

    args = (
        base.traj_amplitude,
        base.traj_center,
        base.traj_omega,
        base.formation_offsets,
        base.z_wave_amp,
        base.z_wave_omega,
    )
    check_grads(jax.jit(f), args, order=1, modes=("fwd", "rev"))


def test_check_grads_keyframe_trajectory_wrt_waypoints_and_times():
    cfg = _cfg(trajectory="keyframes")
    wp = np.array([[0.0, 0.0], [1.0, 2.0], [-1.0, 3.0]])
    base = default_params(cfg, traj_waypoints=wp, traj_times=[1.0, 3.0, 6.0])

    def f(waypoints, times):
        h, hd, hdd = trajectories.desired(cfg, base._replace(traj_waypoints=waypoints, traj_times=times), 4.2)
        return jnp.concatenate([h.ravel(), hd.ravel(), hdd.ravel()])

    check_grads(jax.jit(f), (base.traj_waypoints, base.traj_times), order=1, modes=("fwd", "rev"))


def test_desired_follows_float32_inputs():
    cfg = _cfg()
    p = default_params(cfg, dtype=jnp.float32)
    out = jax.jit(lambda t: trajectories.desired(cfg, p, t))(jnp.float32(3.0))
    assert all(a.dtype == jnp.float32 for a in out)
    assert cfg.trajectory is Trajectory.LEMNISCATE


def test_start_on_the_desired_motion_is_h0_whatever_was_built_before():
    """Assumption 5's x0 = h(0), v0 = ḣ(0) equals h(0) evaluated directly, for builds that share
    the motion and builds that change one motion number, in any order."""
    cfg = _cfg(n_agents=4)
    cases = [dict(), dict(kappa_g=3.0), dict(traj_center=[0.5, -1.0]), dict(traj_amplitude=[1.0, 2.0]),
             dict(traj_omega=0.3), dict(kappa_g=3.0), dict(traj_center=[0.5, -1.0], kappa_f=1.5), dict()]
    for kw in cases + cases[::-1]:
        p = default_params(cfg, **kw)
        want = trajectories.desired(cfg, p, jnp.zeros(()))
        np.testing.assert_allclose(np.asarray(p.x0), np.asarray(want[0]), rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(np.asarray(p.v0), np.asarray(want[1]), rtol=1e-14, atol=1e-15)
        np.testing.assert_array_equal(np.asarray(p.xhat0), np.asarray(p.x0))
