"""The small-problem foundation of the suite (STYLE F24c): a fixed family of tiny scenarios.

Compiles, not sizes, cost a test's time (a new :class:`~jaxtvfc.Config` compiles the closed loop
again, 1-3 s here), while the NumPy oracle's per-step error is ~1e-10 whatever the horizon: 30
steps prove what 6,000 would. So the suite draws its scenarios from one family, built once per
process (``functools.lru_cache``) and shared by every test file; tests vary the *Params* of a
member (``jaxtvfc.with_params`` / ``Params._replace``), which reuses its compiled kernels. A test
that needs a Config of its own says why in one line.

The family (every name is ``{dim}d_{mode}_{iso|gen}[_real]``):

* ``ORACLE``: the 16 combinations mode (none, cl, gain, cl_gain) x dim (2, 3) x filter
  (isotropic, general), 4 agents on a ring with one chord, 30 steps of dt = 0.01. The realism
  layer (sample-and-hold sensing, held commands, latency, saturation, actuator lag) is on in four
  of them, one per mode, covering both dims and both filters. Every member has an attack that is
  active inside the run (an additive bias on agent 1 with a window that ends, a hybrid on agent 3),
  a detector that alarms, GPS rejections in the CL modes, a tuned gain in the tuning modes and a
  saturation that binds when realism is on (``exercised`` asserts all of it).
* ``KINDS``: one Config (2-D, mode cl_gain, isotropic) whose attack slots carry every kind of the
  deception family plus the random walk, replay and stealthy drift, so the kinds vary as Params.
"""

from __future__ import annotations

import functools
import itertools

import numpy as np

import jaxtvfc

DT = 0.01
STEPS = 30
MODES = ("none", "cl", "gain", "cl_gain")
DIMS = (2, 3)
FILTERS = ("iso", "gen")
# (mode -> (dim, filter)) of the members with the realism layer on: each mode once, both dims and
# both filters twice.
REALISM = {"none": (2, "iso"), "cl": (3, "gen"), "gain": (2, "gen"), "cl_gain": (3, "iso")}

_GENERAL = {
    2: dict(
        Q=[[4.0e-4, 1.0e-4], [1.0e-4, 2.0e-4]],
        R_gps=[[3.0e-7, -1.0e-7], [-1.0e-7, 2.0e-7]],
        R_rel=[[2.0e-7, 0.5e-7], [0.5e-7, 4.0e-7]],
        P0=[[5.0e-7, 1.0e-7], [1.0e-7, 3.0e-7]],
    ),
    3: dict(
        Q=[[4.0e-4, 1.0e-4, 0.0], [1.0e-4, 3.0e-4, -0.5e-4], [0.0, -0.5e-4, 2.0e-4]],
        R_gps=[[3.0e-7, -1.0e-7, 0.2e-7], [-1.0e-7, 2.0e-7, 0.0], [0.2e-7, 0.0, 2.5e-7]],
        R_rel=[[2.0e-7, 0.5e-7, 0.0], [0.5e-7, 4.0e-7, 0.3e-7], [0.0, 0.3e-7, 3.0e-7]],
        P0=[[5.0e-7, 0.0, 0.0], [0.0, 3.0e-7, 0.0], [0.0, 0.0, 4.0e-7]],
    ),
}


def name(mode: str, dim: int, filt: str) -> str:
    """The family name of one oracle member."""
    real = "_real" if REALISM[mode] == (dim, filt) else ""
    return f"{dim}d_{mode}_{filt}{real}"


ORACLE = tuple(name(m, d, f) for m, d, f in itertools.product(MODES, DIMS, FILTERS))


def _parse(member: str) -> tuple[str, int, str, bool]:
    head, _, rest = member.partition("d_")
    dim = int(head)
    real = rest.endswith("_real")
    rest = rest.removesuffix("_real")
    mode, _, filt = rest.rpartition("_")
    return mode, dim, filt, real


def sections(member: str) -> dict:
    """``make_scenario`` sections of one oracle member (a fresh dict: callers may edit it)."""
    mode, dim, filt, real = _parse(member)
    if name(mode, dim, filt) != member:
        raise KeyError(member)
    z = [0.0] * (dim - 2)
    sc = dict(
        scenario=dict(n_agents=4, dim=dim, dt=DT, duration=DT * STEPS, mode=mode,
                      isotropic_filter=filt == "iso", record_every=1),
        graph=dict(kind="ring_with_chords", chords=[[1, 3]], weights=[1.0, 0.5, 1.5, 1.0, 2.0]),
        gains=dict(kappa_f=1.5, kappa_g=[2.0, 1.5, 2.0, 2.5],
                   sigma=[[1.0, 0.2] + z, [0.1, 0.8] + z] + ([[0.0, 0.0, 1.0]] if dim == 3 else [])),
        trajectory=dict(center=[0.0] * dim, amplitude=[1.3, -1.2] + [0.2] * (dim - 2), period=6.0),
        attack=[
            dict(agent=1, kind="additive", t_start=0.05, t_end=0.22, bias=[0.8, -0.5] + [0.3] * (dim - 2)),
            dict(agent=3, kind="hybrid", t_start=0.08, delta=1.3, bias=[-0.4, 0.2] + z),
        ],
        tuning=dict(gamma=3.0, t_tune=0.02, kappa_g_max=2.5),
        initial=dict(offset=[0.03, -0.02] + [0.01] * (dim - 2)),
        metrics=dict(window=[0.04, DT * STEPS], recover_eps=1e-3),
    )
    if filt == "gen":
        sc["estimator"] = dict(_GENERAL[dim])
    if real:
        sc["realism"] = dict(latency_steps=1, sense_every=2, command_every=3, u_max=0.8, actuator_tau=0.05)
    return sc


@functools.lru_cache(maxsize=None)
def scenario(member: str) -> jaxtvfc.Scenario:
    """One family member, built once per process (its Config is what the kernels are cached on)."""
    if member == "kinds":
        return _kinds()
    return jaxtvfc.make_scenario(**sections(member))


ATTACK_KINDS = ("additive", "hybrid", "unstable", "u_hybrid", "ramp", "random_walk", "replay", "stealthy_drift")


def _kinds() -> jaxtvfc.Scenario:
    """2-D cl_gain, 4 agents, 30 steps; agent 1 additive, agent 2 random walk, agent 3 replay,
    agent 4 stealthy drift (their Config flags on), so ``attack_*`` Params switch kinds freely."""
    return jaxtvfc.make_scenario(
        scenario=dict(n_agents=4, dim=2, dt=DT, duration=DT * STEPS, mode="cl_gain", record_every=1),
        graph=dict(kind="ring"),
        attack=[
            dict(agent=1, kind="additive", t_start=0.05, bias=[0.8, -0.5]),
            dict(agent=2, kind="random_walk", t_start=0.05, walk=1.0),
            dict(agent=3, kind="replay", t_start=0.1, delay=0.05),
            dict(agent=4, kind="stealthy_drift", t_start=0.05, stealth=0.5),
        ],
        tuning=dict(t_tune=0.02),
        metrics=dict(window=[0.04, DT * STEPS]),
    )


def exercised(sc: jaxtvfc.Scenario, out: dict) -> None:
    """Assert the member really does what its name claims on a run's per-step ``out`` (a dict of
    ``StepOut`` fields): attacks switch on (and the ending one off) inside the run, the detector
    alarms, the CL modes reject GPS, the tuning modes move kappa_g, saturation binds."""
    cfg, p = sc.config, sc.params
    act = np.asarray(out["attack_active"])
    for i in np.nonzero(np.asarray(p.attack_on))[0]:
        assert act[:, i].max() == 1.0 and act[:, i].min() == 0.0, f"agent {i + 1}'s attack is not switched inside the run"
    assert np.any(np.asarray(out["kl"]) >= float(p.chi)), "no alarm: the detector branch is not exercised"
    if cfg.mode.uses_estimate:
        assert not np.all(out["accepted"]), "no GPS rejection: cooperative localization not exercised"
    if cfg.mode.tunes_gain:
        assert np.max(np.abs(np.asarray(out["kappa_g"]) - np.asarray(p.kappa_g))) > 1e-3, "kappa_g never tuned"
    if np.isfinite(float(p.u_max)):
        assert np.max(np.linalg.norm(out["command"], axis=-1)) > float(p.u_max), "saturation never binds"
