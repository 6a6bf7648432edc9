r"""The attack family beyond the paper's kinds (issue 13): random walk, replay, stealthy drift.

* ``check_kind`` refuses each new kind with its number left neutral; the attack-free twin sets the
  new numbers neutral;
* replay: the GPS inside the window equals a hand-built copy of the agent's own recorded positions
  ``delay`` earlier (noise-free, exact);
* random walk: its increments are exactly ``q sqrt(dt) z`` of its own stream, which leaves every
  measurement-noise draw unchanged;
* stealthy drift: in an exact (noise-free) re-simulation the targeted detector's statistic stays
  at or below ``stealth`` x threshold at every step, no alarm is raised, and yet the formation is
  driven off (restoration stated below);
* the new kinds share one compiled kernel, under vmap, with the batch engine.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import jaxtvfc
from jaxtvfc import attacks, noise
from jaxtvfc.errors import ScenarioError


@pytest.mark.parametrize("kind,number", [("random_walk", "walk"), ("replay", "delay"), ("stealthy_drift", "stealth")])
def test_new_kinds_need_their_numbers(kind, number):
    """A new kind with its number neutral would be no attack: refused naming the number."""
    with pytest.raises(ScenarioError, match=rf"attack\[0\]\.{number}"):
        jaxtvfc.make_scenario(attack=[dict(agent=1, kind=kind)])
    value = {"walk": 0.1, "delay": 0.5, "stealth": 0.5}[number]
    sc = jaxtvfc.make_scenario(attack=[dict(agent=1, kind=kind, **{number: value})])
    assert (sc.config.attack_walk, sc.config.replay_buffer > 0, sc.config.attack_stealth) == (
        kind == "random_walk", kind == "replay", kind == "stealthy_drift")


def test_attack_free_twin_neutralizes_the_new_numbers():
    sc = jaxtvfc.make_scenario(attack=[dict(agent=1, kind="custom", walk=0.1, delay=0.5, stealth=0.5,
                                            direction=[1.0, -2.0])])
    free = attacks.attack_free(sc.params)
    for f in ("attack_walk_intensity", "attack_delay", "attack_stealth_target"):
        assert f in attacks.ATTACK_FIELDS and np.all(np.asarray(getattr(free, f)) == 0.0)
    assert np.all(np.asarray(free.attack_stealth_dir) == 1.0)


def test_missing_structure_is_refused():
    """Params asking for a walk/replay/stealth the Config does not compile in raise (never silently none)."""
    sc = jaxtvfc.make_scenario(attack=[dict(agent=1, kind="additive", bias=[1.0, 0.0])])
    cfg = sc.config
    p = sc.params
    for field, value in (("attack_walk_intensity", 0.1), ("attack_delay", 0.5), ("attack_stealth_target", 0.5)):
        bad = p._replace(**{field: jnp.asarray(np.where(np.arange(6) == 0, value, 0.0))})
        with pytest.raises(ScenarioError, match=field):
            jaxtvfc.defaults.validate(cfg, bad)


@pytest.mark.slow  # 6 s in the measured default run: out of the few-minute suite
def test_replay_equals_a_hand_built_delayed_copy():
    """Noise-free: inside the window the GPS of the replayed agent is its own position 0.37 s earlier."""
    dt, delay, t_on, t_off = 0.01, 0.37, 1.0, 2.5
    sc = jaxtvfc.make_scenario(
        scenario=dict(duration=3.0, dt=dt, noise=False),
        attack=[dict(agent=2, kind="replay", delay=delay, t_start=t_on, t_end=t_off)],
    )
    assert sc.config.replay_buffer == 38
    tr = jaxtvfc.simulate(sc, record_every=1).trajectory
    gps, pos = np.asarray(tr.gps)[:, 1], np.asarray(tr.position)[:, 1]
    d = 37
    k = np.arange(len(gps))
    inside = (k * dt >= t_on - 1e-12) & (k * dt < t_off - 1e-12)
    np.testing.assert_array_equal(gps[inside], pos[k[inside] - d])
    np.testing.assert_array_equal(gps[~inside], pos[~inside])
    others = np.delete(np.asarray(tr.gps), 1, axis=1)
    np.testing.assert_array_equal(others, np.delete(np.asarray(tr.position), 1, axis=1))


@pytest.mark.slow  # 8 s in the measured default run: out of the few-minute suite
def test_random_walk_has_its_own_stream():
    """The walk's increments are q sqrt(dt) z_k with z_k the ``walk`` channel of ``draw_noise``, zero
    before the onset; the measurement-noise channels are bit-identical with and without it."""
    q, t_on, dt = 0.3, 0.5, 0.01
    sc = jaxtvfc.make_scenario(
        scenario=dict(duration=1.5, dt=dt, noise=False),
        attack=[dict(agent=3, kind="random_walk", walk=q, t_start=t_on)],
    )
    cfg = sc.config
    key = jr.key(11)
    tr = jaxtvfc.simulate(sc, key, record_every=1).trajectory
    bias = np.asarray(tr.gps)[:, 2] - np.asarray(tr.position)[:, 2]
    z = np.stack([np.asarray(noise.draw_noise(cfg, key, k, jnp.float64).walk)[2] for k in range(cfg.n_steps)])
    k_on = int(round(t_on / dt))
    assert np.all(bias[:k_on] == 0.0)
    np.testing.assert_allclose(np.diff(bias[k_on - 1:], axis=0), q * np.sqrt(dt) * z[k_on:], rtol=1e-9, atol=1e-15)
    # Measurement noise unchanged by the new channel (noisy twin of the config, with and without it).
    cfg_n = cfg.replace(noise=True)
    for k in (0, 7, 123):
        a = noise.draw_noise(cfg_n, key, k, jnp.float64)
        b = noise.draw_noise(cfg_n.replace(attack_walk=False), key, k, jnp.float64)
        assert b.walk is None and a.walk is not None
        for f in ("gps", "vel", "rel", "relvel"):
            np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)))


_STEALTH_T = 20.0


@functools.lru_cache(maxsize=None)
def _stealth_run(kind, target, attack=True):
    atk = [dict(agent=1, kind="stealthy_drift", stealth=target, t_start=5.0, direction=[1.0, 0.5])]
    sc = jaxtvfc.make_scenario(
        scenario=dict(duration=_STEALTH_T, noise=False, mode="cl_gain"),
        detector=dict(kind=kind),
        attack=atk if attack else [],
        tuning=dict(t_tune=2.0),
    )
    res = jaxtvfc.simulate(sc, record_every=1)
    return sc, res


@pytest.mark.slow  # 20 s in the measured default run: out of the few-minute suite
@pytest.mark.parametrize("kind", ["kl", "nis", "nis_window", "cusum"])
def test_stealthy_drift_stays_below_target_yet_drives_the_formation_off(kind):
    """Noise-free re-simulation (the attacker's prediction is then exact): the targeted statistic
    is <= target x threshold at every step (and reaches it), never an alarm, beta stays above
    chi_beta so cl_gain keeps trusting the GPS; yet agent 1 is dragged off its desired position and
    the run is not recovered against its attack-free twin. Measured (20 s, onset 5 s, stealth 0.4):
    error at 20 s 0.34 / 0.29 / 0.054 / 0.25 m, restoration R_s 2.02 / 1.76 / 0.38 / 1.54 s,
    min index 0.73 / 0.77 / 0.945 / 0.79 for kl / nis / nis_window / cusum (the window's budget,
    shared by W steps, slows the drift most)."""
    target = 0.4
    sc, res = _stealth_run(kind, target)
    p = sc.params
    thr = float(p.chi if kind == "kl" else p.det_threshold)
    tr, s = res.trajectory, res.summary
    stat = np.asarray(tr.kl)[:, 0]
    k_on = int(round(5.0 / sc.config.dt))
    assert np.all(stat <= target * thr * (1 + 1e-9) + 1e-12), (stat.max(), target * thr)
    assert stat[k_on + 50:].max() >= 0.99 * target * thr  # it uses its whole budget
    assert not bool(np.asarray(s.detected)[0]) and float(s.false_alarm_rate) == 0.0
    assert np.all(np.asarray(tr.beta)[:, 0] >= 1 - target - 1e-9)
    err = np.linalg.norm(np.asarray(tr.position)[:, 0] - np.asarray(tr.desired)[:, 0], axis=-1)
    assert err[-1] > 0.04 and err[-1] > 20 * err[:k_on].max(), (err[-1], err[:k_on].max())
    assert not bool(s.recovered) and float(s.restoration) > 0.3 and float(s.min_index) < 0.96


@pytest.mark.slow  # 20 s in the measured default run: out of the few-minute suite
def test_new_kinds_share_one_kernel_under_vmap_and_the_batch_engine():
    """Additive, random walk, replay and stealthy drift as four variants of one Config: vmap of
    ``simulate_one`` equals each single run; the fast batch engine (per-variant keys) equals both."""
    base = jaxtvfc.make_scenario(
        scenario=dict(duration=1.5, mode="cl", attack_walk=True, replay_buffer=40, attack_stealth=True),
        attack=[dict(agent=1, kind="additive", bias=[0.05, 0.0], t_start=0.5)],
    )
    cfg, p0 = base.config, base.params
    row = lambda v: jnp.asarray(np.where(np.arange(6) == 0, v, 0.0))  # noqa: E731
    zero = p0._replace(attack_bias=jnp.zeros_like(p0.attack_bias))
    variants = [
        p0,
        zero._replace(attack_walk_intensity=row(0.2)),
        zero._replace(attack_delay=row(0.3)),
        zero._replace(attack_stealth_target=row(0.5)),
    ]
    for v in variants:
        jaxtvfc.defaults.validate(cfg, v)
    batched = jaxtvfc.engine.stack_params(variants)
    keys = jr.split(jr.key(5), 4)
    vm = jax.jit(jax.vmap(lambda p, k: jaxtvfc.simulate_one(cfg, p, k, 0).summary))(batched, keys)
    fast = jaxtvfc.engine.run(cfg, batched, keys, noise="independent").summary
    for i, v in enumerate(variants):
        one = jaxtvfc.simulate((cfg, v), keys[i], record_every=0).summary
        for name, a in one._asdict().items():
            np.testing.assert_allclose(np.asarray(getattr(vm, name))[i], np.asarray(a), rtol=1e-9, atol=1e-12, err_msg=name)
            np.testing.assert_allclose(np.asarray(getattr(fast, name))[i], np.asarray(a), rtol=1e-9, atol=1e-12, err_msg=name)
    assert np.all(np.asarray(vm.detected)[:3, 0])  # additive, walk and replay are seen (and isolated by cl)


@pytest.mark.slow  # 13 s in the measured default run: out of the few-minute suite
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_attack_family_preserves_dtype(dtype):
    """STYLE D19: random walk, replay and stealthy drift in one run keep float32 / float64."""
    sc = jaxtvfc.make_scenario(
        scenario=dict(duration=0.6, mode="cl_gain"),
        tuning=dict(t_tune=0.1),
        attack=[dict(agent=1, kind="random_walk", walk=0.05, t_start=0.2),
                dict(agent=2, kind="replay", delay=0.1, t_start=0.2),
                dict(agent=3, kind="stealthy_drift", stealth=0.5, t_start=0.2)],
    )
    p = jax.tree_util.tree_map(lambda x: x.astype(dtype), sc.params)
    res = jaxtvfc.simulate((sc.config, p), jr.key(1), record_every=1)
    for leaf in jax.tree_util.tree_leaves((res.summary, res.trajectory)):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert leaf.dtype == dtype
            assert np.all(np.isfinite(np.asarray(leaf)))
    gps, pos = np.asarray(res.trajectory.gps), np.asarray(res.trajectory.position)
    assert np.abs(gps[30:, 1] - pos[30:, 1]).max() > 0.02  # the replay (0.1 s at ~1 m/s) acts
