"""The extension API (``jaxtvfc.extend``, ``docs/extending.md``) and the example plug-ins.

* the SPRT detector of ``examples/plugins/sprt.py`` against an independent NumPy loop of Wald's
  recursion (both filters), through the public ``detector.detector_step``;
* the oscillating spoof of ``examples/plugins/oscillating.py`` against its closed form in a
  noise-free closed loop;
* plug-in numbers as scenario keys (file, bounds, sweep keys), loading (scenario, CLI flag, entry
  points) and the refusals of bad plug-ins, one per rule.

The plug-in Configs are new (3-4 agents, a few steps): the tiny family has no plug-in kind. Every
test restores the kind tables and the file schema afterwards (``registry`` fixture), so no other
test sees the example kinds.
"""

from __future__ import annotations

import copy
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import jaxtvfc
import jaxtvfc.kinds as kinds
import jaxtvfc.scenario as scenario_mod
from jaxtvfc import detector, extend

EXAMPLES = ("examples.plugins.sprt", "examples.plugins.oscillating")


@pytest.fixture
def registry():
    """Snapshot and restore the kind tables, the schema and the imported example modules."""
    saved = {t: dict(getattr(kinds, t)) for t in ("DETECTORS", "ATTACKS", "CONTROL_LAWS")}
    schema = copy.deepcopy({s: dict(v) for s, v in scenario_mod.SCHEMA.items()})
    keys = dict(scenario_mod._PLUGIN_KEYS)
    yield
    for t, v in saved.items():
        table = getattr(kinds, t)
        table.clear()
        table.update(v)
    for s, v in schema.items():
        scenario_mod.SCHEMA[s].clear()
        scenario_mod.SCHEMA[s].update(v)
    scenario_mod._PLUGIN_KEYS.clear()
    scenario_mod._PLUGIN_KEYS.update(keys)
    plug_dir = (Path(__file__).resolve().parents[1] / "examples" / "plugins").as_posix()
    for name, mod in list(sys.modules.items()):  # by module name, or imported from a .py path
        if name.startswith("examples.plugins") or str(getattr(mod, "__file__", "") or "").startswith(plug_dir):
            del sys.modules[name]


def test_plugin_paths_are_relative_to_their_file(registry, tmp_path, monkeypatch):
    """``plugins = ["sprt.py", ...]`` in ``examples/plugins/sweep.toml`` is read relative to that
    file, from any working directory (the console script has no repository on ``sys.path``); a
    missing file is refused naming its entry."""
    from jaxtvfc.errors import ScenarioError

    repo = Path(__file__).resolve().parents[1]
    monkeypatch.chdir(tmp_path)
    doc, _ = scenario_mod.read_toml(repo / "examples" / "plugins" / "sweep.toml")
    assert doc["plugins"] == [str(repo / "examples" / "plugins" / f) for f in ("sprt.py", "oscillating.py")]
    scenario_mod.load_plugins(doc["plugins"])
    assert kinds.DETECTORS["sprt"].plugin == "sprt" and "oscillating" in kinds.ATTACKS
    scenario_mod.load_plugins(doc["plugins"])  # a second load is a no-op, not a name clash
    with pytest.raises(ScenarioError, match=r"plugins\[0\].*no plug-in file"):
        scenario_mod.load_plugins(["nowhere/det.py"])


def _sections(**over):
    sc = dict(plugins=list(EXAMPLES),
              scenario=dict(n_agents=3, dim=2, dt=0.01, duration=0.2, mode="cl_gain", record_every=1),
              graph=dict(kind="path"), detector=dict(kind="sprt", sprt_lambda=3.0),
              attack=[dict(agent=1, kind="oscillating", t_start=0.05, t_end=0.15, osc_amplitude=0.02,
                           osc_period=0.08)],
              tuning=dict(t_tune=0.0), metrics=dict(window=[0.0, 0.2]))
    sc.update(over)
    return sc


def _sprt_numpy(nis, lam, alpha, beta, n):
    """Wald's repeated SPRT, by hand: L += llr; statistic L; restart at 0 on either decision."""
    A, B = np.log((1 - beta) / alpha), np.log(beta / (1 - alpha))
    L = np.zeros(nis.shape[1])
    stats, states = [], []
    for e in nis:
        stat = L + 0.5 * (1 - 1 / lam) * e - 0.5 * n * np.log(lam)
        L = np.where((stat >= A) | (stat <= B), 0.0, stat)
        stats.append(stat)
        states.append(L)
    return np.array(stats), np.array(states), A


@pytest.mark.parametrize("iso", [True, False], ids=["isotropic", "general"])
def test_sprt_is_walds_recursion(registry, iso):
    sc = jaxtvfc.make_scenario(**_sections(scenario=dict(n_agents=3, dim=2, dt=0.01, duration=0.2,
                                                         isotropic_filter=iso)))
    cfg, p = sc.config, sc.params
    assert cfg.detector == "sprt" and float(kinds.numbers(cfg, p).sprt_lambda) == 3.0
    rng = np.random.default_rng(0)
    N, n, K = 3, 2, 40
    R = np.asarray(p.R_gps)
    state = detector.init_detector(cfg, p)
    nis_ref, got_stat, got_state, got_alarm = [], [], [], []
    for k in range(K):
        x = rng.normal(size=(N, n))
        if iso:
            info = rng.uniform(1e6, 4e6, N)
            S = (1 / info + R[0, 0])[:, None, None] * np.eye(n)
        else:
            A = rng.normal(size=(N, n, n)) * 3e-4
            P = A @ np.swapaxes(A, 1, 2) + 1e-7 * np.eye(n)
            info = np.linalg.inv(P)
            S = P + R
        scale = 4.0 if k >= 20 else 1.0  # inflated innovations from step 20: the test must alarm
        nu = np.einsum("kij,kj->ki", np.linalg.cholesky(S), rng.normal(size=(N, n))) * scale
        nis_ref.append(np.einsum("ki,kij,kj->k", nu, np.linalg.inv(S), nu))
        prior = (jnp.asarray(x), jnp.asarray(info))
        state, out = detector.detector_step(cfg, p, state, prior, prior, jnp.asarray(x + nu), jnp.asarray(k * 0.01))
        got_stat.append(np.asarray(out.statistic))
        got_state.append(np.asarray(state))
        got_alarm.append(np.asarray(out.alarm))
    stats, states, A = _sprt_numpy(np.array(nis_ref), 3.0, 1e-3, 0.1, n)
    np.testing.assert_allclose(np.array(got_stat), stats, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.array(got_state), states, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(np.array(got_alarm), stats >= A)
    assert np.array(got_alarm)[20:].any() and not np.array(got_alarm)[:5].any()


def test_oscillating_spoof_is_its_closed_form(registry):
    sc = jaxtvfc.make_scenario(**_sections(scenario=dict(n_agents=3, dim=2, dt=0.01, duration=0.2, noise=False,
                                                         record_every=1)))
    tr = jaxtvfc.simulate(sc).trajectory
    t = np.asarray(tr.time)
    bias = np.asarray(tr.gps) - np.asarray(tr.position)
    inside = (t >= 0.05) & (t < 0.15)
    want = np.where(inside, 0.02 * np.sin(2 * np.pi * (t - 0.05) / 0.08) / np.sqrt(2), 0.0)
    np.testing.assert_allclose(bias[:, 0, 0], want, atol=1e-12)
    np.testing.assert_allclose(bias[:, 0, 1], want, atol=1e-12)
    np.testing.assert_array_equal(bias[:, 1:], 0.0)  # agents 2, 3 are not attacked
    assert np.abs(want).max() > 0.99 * 0.02 / np.sqrt(2)  # the sway reaches its amplitude (per axis) in the run


def test_plugin_numbers_are_scenario_keys(registry):
    sc = jaxtvfc.make_scenario(**_sections())
    cfg, p = sc.config, sc.params
    layout = {s.decl.key: s for s in kinds.plugin_layout(cfg)}
    assert list(layout) == ["detector.sprt_lambda", "detector.sprt_alpha", "detector.sprt_beta",
                            "attack[].osc_amplitude", "attack[].osc_period"]
    assert cfg.n_plugin_numbers == 3 + 2 * 3 and p.plugin_numbers.shape == (9,)
    v = kinds.numbers(cfg, p)
    assert float(v.sprt_lambda) == 3.0 and float(v.sprt_alpha) == 1e-3  # given, default
    np.testing.assert_array_equal(np.asarray(v.osc_amplitude), [0.02, 0.0, 0.0])  # agent 1's table, default
    with pytest.raises(jaxtvfc.ScenarioError, match=r"^detector\.sprt_lambda: must be > 1, got 0\.5"):
        jaxtvfc.make_scenario(**_sections(detector=dict(kind="sprt", sprt_lambda=0.5)))
    with pytest.raises(jaxtvfc.ScenarioError, match=r"attack\[0\]\.osc_period: must be > 0"):
        jaxtvfc.make_scenario(**_sections(attack=[dict(agent=1, kind="oscillating", osc_period=-1.0)]))
    from jaxtvfc.sweep.spec import parse_key

    assert parse_key("detector.sprt_beta", "k")[1] == ("sprt_beta", None)
    assert parse_key("attack[0].osc_amplitude", "k")[1] == ("osc_amplitude", None)


def _bad(**attrs):
    base = dict(name="bad", numbers=(extend.Number("bad_h", 1.0),), init=staticmethod(lambda cfg, p: jnp.zeros(3)),
                step=staticmethod(lambda cfg, p, s, inp: (s, jnp.zeros(3))),
                threshold=staticmethod(lambda cfg, p: p.bad_h))
    base.update(attrs)
    return type("Bad", (), base)


def _grow(cfg, p, s, inp):
    return jnp.concatenate([s, s[:1]]), jnp.zeros(cfg.n_agents)


def _branch(cfg, p, s, inp):
    if inp.gps[0, 0] > 0:  # a Python branch on a traced value
        return s, jnp.zeros(cfg.n_agents)
    return s, jnp.ones(cfg.n_agents)


BAD = [
    ("wrong signature", _bad(step=staticmethod(lambda cfg, state: (state, state))),
     r"wrong signature: step\(cfg, state\); the detector protocol is step\(cfg, p, state, inp\)"),
    ("number without a default", _bad(numbers=(extend.Number("bad_h"),)), r"number 'bad_h' has no default"),
    ("state changes shape", _bad(step=staticmethod(_grow)), r"the state changes shape in a step"),
    ("python branch on a traced value", _bad(step=staticmethod(_branch)),
     r"step branches in Python on a traced value .* jnp\.where"),
    ("kind name taken", _bad(name="kl"), r"detector kind 'kl' is already registered by jaxtvfc \(built-in\)"),
    ("number named like a Params field", _bad(numbers=(extend.Number("chi", 1.0),)),
     r"number 'chi' is the name of a built-in Params field"),
    ("statistic of the wrong shape", _bad(step=staticmethod(lambda cfg, p, s, inp: (s, jnp.zeros(())))),
     r"step must return \(state, statistic \(3,\)\), got a statistic of shape \(\)"),
]


@pytest.mark.parametrize("case,obj,message", BAD, ids=[c for c, _, _ in BAD])
def test_bad_plugins_are_refused_naming_the_plugin_and_the_rule(registry, case, obj, message):
    before = dict(kinds.DETECTORS)
    with pytest.raises(extend.PluginError, match=message) as err:
        extend.register(obj, module="mypkg.bad")
    assert str(err.value).startswith(f"plug-in mypkg.bad:{obj.name}: ")
    assert kinds.DETECTORS == before  # a refused kind is not left half-registered


def test_loading_from_a_scenario_the_cli_and_entry_points(registry, monkeypatch, capsys):
    with pytest.raises(jaxtvfc.ScenarioError, match=r"^plugins\[0\]: cannot import plug-in module 'no_such_mod'"):
        jaxtvfc.make_scenario(plugins=["no_such_mod"])
    with pytest.raises(jaxtvfc.ScenarioError, match=r"detector\.kind: unknown value 'sprt'.*plugins = \[\.\.\.\]"):
        jaxtvfc.make_scenario(detector=dict(kind="sprt"))  # not loaded yet: the error says how
    from jaxtvfc.cli import main

    assert main(["--plugin", "no_such_mod", "run", "x.toml", "--out", "unused"]) == 2
    assert "ERROR: --plugin[0]: cannot import plug-in module 'no_such_mod'" in capsys.readouterr().err
    import importlib.metadata as md

    eps = md.EntryPoints([md.EntryPoint("sprt", "examples.plugins.sprt", extend.ENTRY_POINT_GROUP)])
    monkeypatch.setattr(md, "entry_points", lambda group=None: eps if group == extend.ENTRY_POINT_GROUP else ())
    assert extend.load_entry_points() == ["examples.plugins.sprt"]
    assert kinds.DETECTORS["sprt"].plugin == "examples.plugins.sprt"


@pytest.mark.slow
def test_plugins_in_sweep_both_engines_report_and_sensitivity(registry, tmp_path, monkeypatch):
    """What docs/extending.md shows: the example spec swept on both engines (equal tables), its
    report page naming the plug-ins' own keys, and d mean_kl w.r.t. the plug-ins' own numbers
    against central differences (the scenario form and the sweep form of jaxtvfc sensitivity)."""
    import json
    from pathlib import Path

    import pandas as pd

    from jaxtvfc.cli import main

    repo = Path(__file__).resolve().parents[1]
    monkeypatch.chdir(repo)
    tables = {}
    for eng in ("soa", "vmap"):
        monkeypatch.setenv("JAXTVFC_ENGINE", eng)
        assert main(["sweep", "examples/plugins/sweep.toml", "--out", str(tmp_path / eng)]) == 0
        tables[eng] = pd.read_parquet(tmp_path / eng / "table.parquet")
    monkeypatch.delenv("JAXTVFC_ENGINE")
    a, b = tables["soa"], tables["vmap"]
    assert list(a.columns) == list(b.columns) and "detector.sprt_lambda" in a.columns
    for col in a.columns:
        if a[col].dtype.kind == "f":
            np.testing.assert_allclose(a[col], b[col], rtol=1e-9, atol=1e-12, err_msg=col)
        else:
            assert a[col].astype(str).tolist() == b[col].astype(str).tolist(), col
    assert main(["report", str(tmp_path / "soa")]) == 0
    page = (tmp_path / "soa" / "report.html").read_text()
    assert "detector.sprt_lambda" in page and "attack[0].osc_amplitude" in page
    assert main(["sensitivity", "examples/plugins/scenario.toml", "--wrt", "detector.sprt_lambda",
                 "--objective", "mean_kl", "--check-fd", "--json", str(tmp_path / "s.json")]) == 0
    rows = json.loads((tmp_path / "s.json").read_text())["rows"]
    row = rows[0]
    assert abs(row["derivative"] - row["fd"]) <= 1e-6 * abs(row["fd"]) and abs(row["fd"]) > 0.1
    # The sweep form: d mean_kl / d (each plug-in's own number) at every row, central differences at 2.
    assert main(["sensitivity", "examples/plugins/sweep.toml", "--wrt", "detector.sprt_lambda,attack[0].osc_amplitude",
                 "--objective", "mean_kl", "--check-fd", "--fd-points", "2", "--out", str(tmp_path / "sw")]) == 0
    fd = pd.read_parquet(tmp_path / "sw" / "fd.parquet")
    assert set(fd["input"]) == {"detector.sprt_lambda", "attack[0].osc_amplitude"}
    assert (fd["rel_err"] < 1e-6).all() and (fd["fd"].abs() > 0.1).all()


def test_sprt_stealth_rule_puts_the_statistic_on_its_target(registry):
    """The SPRT's optional ``stealth`` rule (its inverse for the stealthy drift): the innovation
    mu with mu^T M mu = m makes the next statistic exactly target x threshold."""
    sc = jaxtvfc.make_scenario(**_sections(attack=[dict(agent=1, kind="stealthy_drift", t_start=0.0, stealth=0.4)]))
    cfg, p = sc.config, sc.params
    rng = np.random.default_rng(1)
    state = jnp.asarray(rng.uniform(-0.5, 1.0, 3))
    x = jnp.asarray(rng.normal(size=(3, 2)))
    prior = (x, jnp.asarray(rng.uniform(1e6, 4e6, 3)))
    M, m = detector.stealth_budget(cfg, p, state, prior)
    e = np.array([0.6, 0.8])
    mu = np.sqrt(np.asarray(m) / np.asarray(M))[:, None] * e  # isotropic: M = M_i I
    _, out = detector.detector_step(cfg, p, state, prior, prior, x + jnp.asarray(mu))
    target = np.asarray(p.attack_stealth_target) * np.log((1 - 0.1) / 1e-3)
    np.testing.assert_allclose(np.asarray(out.statistic)[0], target[0], rtol=1e-9)


class _Mixing:
    """A control-law plug-in: eq:control:input with the global term weighted by mix."""

    name = "mixing"
    numbers = (extend.Number("mix", 1.0, "weight of the global term", lo=0.0),)

    @staticmethod
    def control(cfg, p, inp):
        return inp.h_ddot - jnp.einsum("kij,kj->ki", p.sigma, inp.v_err) \
            - p.mix * inp.kappa_g[:, None] * inp.f_global - p.kappa_f * inp.f_local


def test_control_law_plugin_reproduces_the_paper_law_at_mix_1(registry):
    """At mix = 1 the plug-in is eq:control:input (controller.paper_law): the same closed loop as
    the built-in law to rounding; at mix = 0.5 it is not (so the comparison can fail)."""
    import tests.tiny as tiny

    extend.register(_Mixing, module="tests.test_extend")
    base = tiny.scenario("2d_cl_gain_iso")
    ref = np.asarray(jaxtvfc.simulate(base, seed=2).trajectory.position)
    sc = jaxtvfc.make_scenario(**{**tiny.sections("2d_cl_gain_iso"),
                                  "scenario": {**tiny.sections("2d_cl_gain_iso")["scenario"], "control_law": "mixing"}})
    assert sc.config.control_law == "mixing" and sc.params.plugin_numbers.shape == (1,)
    got = np.asarray(jaxtvfc.simulate(sc, seed=2).trajectory.position)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
    half = jaxtvfc.with_params(sc, plugin_numbers=[0.5])
    assert np.max(np.abs(np.asarray(jaxtvfc.simulate(half, seed=2).trajectory.position) - ref)) > 1e-6


def test_attack_search_searches_a_plugin_attacks_own_numbers(registry, tmp_path, monkeypatch, capsys):
    """``jaxtvfc attack-search SCENARIO --numbers attack[0].osc_amplitude=LO:HI``: the plug-in
    attack's own number searched in its box under the SPRT's stealth bound. Checked independently
    by re-running the found value through the public ``simulate`` (its summary's
    restoration_window and the recorded statistic of the attacked agent, below stealth x the SPRT's
    threshold A = ln((1-beta)/alpha)); a search that refuses a non-attack key names it."""
    import json
    import math

    from jaxtvfc.cli import main
    from jaxtvfc.cli._common import load_scenario

    repo = Path(__file__).resolve().parents[1]
    scen = repo / "examples" / "plugins" / "scenario.toml"
    out = tmp_path / "s"
    # From a stealthy start (0.5 mm; the file's 4 mm is seen by the SPRT) the search raises the sway.
    assert main(["attack-search", str(scen), "attack[0].osc_amplitude=0.0005", "--numbers",
                 "attack[0].osc_amplitude=0.0001:0.01", "--steps", "6", "--lr", "0.1", "--stealth", "0.9",
                 "--out", str(out)]) == 0
    rep = json.loads((out / "attack_numbers.json").read_text())
    found = rep["numbers"]["attack[0].osc_amplitude"]["found"]
    assert 0.0005 < found <= 0.01 and rep["detected"] is False
    sc = load_scenario(scen, [f"attack[0].osc_amplitude={found!r}"])
    r = jaxtvfc.simulate(sc, seed=0, record_every=1)
    np.testing.assert_allclose(float(r.summary.restoration_window), rep["damage"], rtol=1e-9)
    tau = math.log((1 - 0.1) / 1e-3)
    np.testing.assert_allclose(rep["threshold"], tau, rtol=1e-12)
    stat = np.asarray(r.trajectory.kl)[:, 0]  # [[attack]] agent = 1 (1-based)
    assert stat.max() < 0.9 * tau and np.isclose(stat.max() / tau, rep["max_statistic_over_threshold"], rtol=1e-9)
    assert rep["damage"] > rep["damage_start"]
    capsys.readouterr()
    assert main(["attack-search", str(scen), "--numbers", "detector.sprt_lambda=1.5:5", "--out", str(out)]) == 2
    assert "--numbers" in capsys.readouterr().err
