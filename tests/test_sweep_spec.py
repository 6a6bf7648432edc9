"""Sweep specs (``jaxtvfc.sweep.spec``): parsing, the bad-spec table, and the plan.

* a table of malformed specs, each refused with :class:`jaxtvfc.errors.SweepError` naming the key
  as written in the spec (``sweep.grid[1].values[3]``), before anything runs;
* the plan's batched Params equal, bit for bit and row by row, ``build_scenario`` of every
  variant's resolved TOML, on a spec family that covers every derived default, structural keys,
  topologies, moving attack rows and plug-in numbers; a combination of valid points that breaks
  a rule is refused with the error ``build_scenario`` gives that variant;
* the variant order is row-major over the axes; random axes are reproducible from the seed;
* dotted command-line overrides parse as TOML values and are checked like spec keys.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
import pytest

from jaxtvfc.errors import SweepError
from jaxtvfc.params import Params
from jaxtvfc.scenario import build_scenario
from jaxtvfc.sweep import load_spec, parse_override, plan, variant_document

BASE = """
[scenario]
duration = 2.0
mode = "none"
[[attack]]
agent = 1
kind = "additive"
t_start = 0.5
t_end = 1.5
bias = [1.0, 1.0]
"""
# A metrics window inside the 2 s run: `jaxtvfc run`, and so every sweep variant, refuses the default
# [15, 40] s window of a 2 s run (it holds no step).
WINDOWED = BASE + "[metrics]\nwindow = [0.5, 2.0]\n"


def _spec(tmp_path: Path, body: str, base: str = WINDOWED) -> Path:
    (tmp_path / "base.toml").write_text(textwrap.dedent(base))
    path = tmp_path / "spec.toml"
    path.write_text(textwrap.dedent(body))
    return path


HEAD = '[sweep]\nbase = "base.toml"\n'

BAD_SPECS = [
    # (id, spec body, expected .field, phrase)
    ("no-sweep-table", "[base]\n", "sweep", "required"),
    ("unknown-section", HEAD + "[sweeps]\n", "sweeps", "unknown section"),
    ("unknown-sweep-key", HEAD + "sed = 3\n", "sweep.sed", "unknown key"),
    ("missing-base-file", '[sweep]\nbase = "nope.toml"\n', "sweep.base", "cannot read"),
    ("seeds-zero", HEAD + "seeds = 0\n", "sweep.seeds", ">= 1"),
    ("seeds-float", HEAD + "seeds = 2.5\n", "sweep.seeds", "integer"),
    ("noise-mode", HEAD + 'noise = "shared"\n', "sweep.noise", "common, independent"),
    ("metric-name", HEAD + 'metrics = ["restoration", "speed"]\n', "sweep.metrics[1]", "unknown metric"),
    ("grid-unknown-key", HEAD + '[[sweep.grid]]\nkey = "gains.kappa_x"\nvalues = [1.0]\n', "sweep.grid[0].key",
     "unknown key"),
    ("grid-unknown-section", HEAD + '[[sweep.grid]]\nkey = "gainz.kappa_g"\nvalues = [1.0]\n', "sweep.grid[0].key",
     "unknown section"),
    ("grid-empty", HEAD + '[[sweep.grid]]\nkey = "gains.kappa_g"\nvalues = []\n', "sweep.grid[0].values", "non-empty"),
    ("grid-two-spaces", HEAD + '[[sweep.grid]]\nkey = "gains.kappa_g"\nvalues = [1.0]\nlinspace = [0, 1, 3]\n',
     "sweep.grid[0]", "exactly one"),
    ("grid-linspace-shape", HEAD + '[[sweep.grid]]\nkey = "gains.kappa_g"\nlinspace = [0, 1]\n',
     "sweep.grid[0].linspace", "[lo, hi, n]"),
    ("grid-logspace-nonpositive", HEAD + '[[sweep.grid]]\nkey = "estimator.chi"\nlogspace = [0, 2, 3]\n',
     "sweep.grid[0].logspace", "> 0"),
    ("grid-range-floats", HEAD + '[[sweep.grid]]\nkey = "graph.seed"\nrange = [0, 2.5]\n', "sweep.grid[0].range",
     "integers"),
    ("grid-range-empty", HEAD + '[[sweep.grid]]\nkey = "graph.seed"\nrange = [5, 5]\n', "sweep.grid[0].range", "empty"),
    ("grid-nan", HEAD + '[[sweep.grid]]\nkey = "gains.kappa_g"\nvalues = [1.0, nan]\n', "sweep.grid[0].values[1]",
     "finite"),
    ("grid-negative-gain", HEAD + '[[sweep.grid]]\nkey = "gains.kappa_g"\nvalues = [1.0, 2.0, -1.0, 3.0]\n',
     "sweep.grid[0].values[2]", ">= 0"),
    ("grid-wrong-shape", HEAD + '[[sweep.grid]]\nkey = "attack[0].bias"\nvalues = [[1.0, 1.0], [1.0, 2.0, 3.0]]\n',
     "sweep.grid[0].values[1]", "list of 2"),
    ("grid-wrong-type", HEAD + '[[sweep.grid]]\nkey = "scenario.n_agents"\nvalues = [6, 6.5]\n',
     "sweep.grid[0].values[1]", "integer"),
    ("grid-N-below-3", HEAD + '[[sweep.grid]]\nkey = "scenario.n_agents"\nvalues = [6, 2]\n', "sweep.grid[0].values[1]",
     ">= 3"),
    ("grid-disconnected", '[sweep]\n[[sweep.grid]]\nkey = "graph.edges"\nvalues = [[[1, 2], [2, 3], [3, 1]], '
     '[[1, 2], [2, 3], [4, 5], [5, 6]]]\n[base.graph]\nkind = "explicit"\nedges = [[1, 2], [2, 3], [3, 4], [4, 5], '
     '[5, 6], [6, 1]]\n', "sweep.grid[0].values[0]", "disconnected"),
    ("grid-bad-mode", HEAD + '[[sweep.grid]]\nkey = "scenario.mode"\nvalues = ["none", "robust"]\n',
     "sweep.grid[0].values[1]", "allowed"),
    ("attack-table-missing", HEAD + '[[sweep.grid]]\nkey = "attack[1].delta"\nvalues = [2.0]\n', "sweep.grid[0]",
     "1 [[attack]] table"),
    ("attack-without-index", HEAD + '[[sweep.grid]]\nkey = "attack.delta"\nvalues = [2.0]\n', "sweep.grid[0].key",
     "attack[0]"),
    ("key-twice", HEAD + '[[sweep.grid]]\nkey = "gains.kappa_g"\nvalues = [1.0]\n[[sweep.grid]]\nkey = "gains.kappa_g"\n'
     "values = [2.0]\n", "sweep.grid[1]", "already swept"),
    ("zip-unequal", HEAD + '[[sweep.zip]]\nkeys = ["attack[0].t_start", "attack[0].t_end"]\nvalues = [[0.2, 1.0], [0.3]]\n',
     "sweep.zip[0].values[1]", "one value per key"),
    ("zip-window-reversed", HEAD + '[[sweep.zip]]\nkeys = ["attack[0].t_start", "attack[0].t_end"]\n'
     "values = [[0.2, 1.0], [1.2, 0.8]]\n", "sweep.zip[0].values[1]", "t_start"),
    ("random-no-n", HEAD + '[sweep.random]\n"gains.kappa_g" = { uniform = [0.0, 1.0] }\n', "sweep.random.n", "required"),
    ("random-bad-dist", HEAD + '[sweep.random]\nn = 4\n"gains.kappa_g" = { beta = [1.0, 1.0] }\n',
     'sweep.random."gains.kappa_g".beta', "unknown distribution"),
    ("random-reversed", HEAD + '[sweep.random]\nn = 4\n"gains.kappa_g" = { uniform = [2.0, 1.0] }\n',
     'sweep.random."gains.kappa_g".uniform', "lo < hi"),
    ("random-out-of-bounds", HEAD + '[sweep.random]\nn = 50\n"gains.kappa_g" = { uniform = [-1.0, 1.0] }\n',
     "sweep.random", ">= 0"),
    ("set-unknown-key", HEAD + '[sweep.set]\n"scenario.durration" = 3.0\n', 'sweep.set."scenario.durration"',
     "unknown key"),
    ("set-bad-value", HEAD + '[sweep.set]\n"scenario.dt" = -0.01\n', 'sweep.set."scenario.dt"', "> 0"),
    ("neutral-kind", HEAD + '[[sweep.grid]]\nkey = "attack[0].bias"\nvalues = [[1.0, 0.0], [0.0, 0.0]]\n',
     "sweep.grid[0].values[1]", "needs bias"),
]


@pytest.mark.parametrize("name,body,field,phrase", BAD_SPECS, ids=[b[0] for b in BAD_SPECS])
def test_bad_spec_is_refused_naming_the_key(tmp_path, name, body, field, phrase):
    del name
    path = _spec(tmp_path, body)
    with pytest.raises(SweepError) as info:
        plan(load_spec(path))
    # A drawn value is named by its draw: sweep.random[17].
    assert info.value.field == field or info.value.field.startswith(field + "["), str(info.value)
    assert phrase in info.value.message, info.value.message


def test_plan_equals_building_every_variant(tmp_path):
    """The assembled Params (per-point leaf differences) equal full builds of every variant."""
    path = _spec(tmp_path, HEAD + textwrap.dedent("""
        seeds = 2
        [[sweep.grid]]
        key = "gains.kappa_g"          # also moves the default tuning.kappa_g_max
        values = [0.5, 1.0, 2.5]
        [[sweep.grid]]
        key = "scenario.mode"          # structural: one group per mode
        values = ["none", "cl_gain"]
        [[sweep.zip]]
        keys = ["attack[0].t_start", "attack[0].t_end"]
        values = [[0.2, 1.0], [0.4, 1.8]]
        [sweep.random]
        n = 3
        "attack[0].delta" = { uniform = [1.5, 2.5] }
    """))
    spec = load_spec(path)
    p = plan(spec)
    assert spec.n_variants == 3 * 2 * 2 * 3 == len(p.variants)
    assert len(p.groups) == 2 and {g.config.mode.value for g in p.groups} == {"none", "cl_gain"}
    assert "kappa_g_max" in p.groups[0].varying
    rows = p.variants
    for g in p.groups:
        for b, v in enumerate(g.variants):
            point = []
            for a, axis in enumerate(spec.axes):
                n_after = int(np.prod([len(x.points) for x in spec.axes[a + 1:]]))
                point.append((int(v) // n_after) % len(axis.points))
            sc = build_scenario(variant_document(spec, tuple(int(i) for i in point)))
            assert sc.config == g.config
            for name in Params._fields:
                leaf = np.asarray(getattr(g.params, name))
                got = leaf[b] if name in g.varying else leaf
                np.testing.assert_array_equal(got, np.asarray(getattr(sc.params, name)), err_msg=name)
            assert rows.loc[int(v), "gains.kappa_g"] == spec.axes[0].points[point[0]][0]


def _assert_plan_is_full_builds(spec, p):
    for g in p.groups:
        for b, v in enumerate(g.variants):
            point, rest = [], int(v)
            for a in range(len(spec.axes) - 1, -1, -1):
                point.insert(0, rest % len(spec.axes[a].points))
                rest //= len(spec.axes[a].points)
            sc = build_scenario(variant_document(spec, tuple(point)))
            assert sc.config == g.config
            for name in Params._fields:
                leaf = np.asarray(getattr(g.params, name))
                got = leaf[b] if name in g.varying else leaf
                np.testing.assert_array_equal(got, np.asarray(getattr(sc.params, name)), err_msg=f"{name}, variant {v}")


@pytest.mark.parametrize("draws", [
    # copied keys: the plan fills them by value (a few probes built, not one build per draw)
    '"attack[0].bias" = { uniform = [0.5, 3.0] }\n"attack[0].t_start" = { uniform = [0.1, 0.6] }\n'
    '"gains.kappa_f" = { loguniform = [0.5, 5.0] }\n',
    # the global gain, copied into kappa_g and (its default, max kappa_g) into tuning.kappa_g_max
    '"gains.kappa_g" = { uniform = [0.5, 4.0] }\n',
    # derived numbers: the period sets omega, the false-alarm rate the chi-square threshold
    '"trajectory.period" = { uniform = [10.0, 20.0] }\n"detector.alpha" = { loguniform = [1e-4, 1e-2] }\n',
    # a choice, with a grid axis beside it
    '"attack[0].t_end" = { choice = [1.2, 1.5, 1.9] }\n',
], ids=["copied", "two-leaves", "derived", "choice"])
def test_large_random_axis_plans_as_full_builds(tmp_path, draws):
    """A random axis of many draws (20: above the 16 from which copied keys are filled by value) is
    assembled (by value where the keys are plain copies, else one build per draw) exactly as
    building every variant in full."""
    path = _spec(tmp_path, HEAD + '[[sweep.grid]]\nkey = "gains.sigma"\nvalues = [0.5, 1.0]\n'
                 + "[sweep.random]\nn = 20\n" + draws)
    spec = load_spec(path)
    p = plan(spec)
    assert len(p.variants) == 40
    _assert_plan_is_full_builds(spec, p)


def test_a_random_axis_plans_without_building_every_variant(tmp_path, monkeypatch):
    """2,000 draws: the plan reads each draw's keys (``read_scenario``), never builds (defaults,
    validation) a scenario per draw: the defaults and the rules run once on the batched rows."""
    import jaxtvfc.sweep.variants as variants_mod

    calls = []
    real = variants_mod.build_scenario
    monkeypatch.setattr(variants_mod, "build_scenario", lambda *a, **k: calls.append(1) or real(*a, **k))
    path = _spec(tmp_path, HEAD + '[sweep.random]\nn = 2000\n"attack[0].bias" = { uniform = [0.5, 3.0] }\n'
                 '"gains.kappa_f" = { uniform = [0.5, 5.0] }\n')
    spec = load_spec(path)
    calls.clear()
    p = plan(spec)
    assert len(p.variants) == 2000 and len(calls) <= 2, len(calls)
    kf = np.asarray(p.groups[0].params.kappa_f)
    np.testing.assert_array_equal(kf, [pt[1] for pt in spec.axes[0].points])


def test_large_random_axis_out_of_bounds_draw_is_refused(tmp_path):
    path = _spec(tmp_path, HEAD + '[sweep.random]\nn = 50\n"gains.kappa_f" = { normal = [0.3, 1.0] }\n')
    with pytest.raises(SweepError) as err:
        plan(load_spec(path))
    assert err.value.field.startswith("sweep.random[") and "kappa_f" in err.value.message


def test_axes_touching_the_same_leaf_combine_like_the_document(tmp_path):
    """A given ``tuning.kappa_g_max`` wins over its default (max kappa_g), whatever the order of the axes."""
    path = _spec(tmp_path, HEAD + textwrap.dedent("""
        [[sweep.grid]]
        key = "gains.kappa_g"
        values = [0.5, 3.0]
        [[sweep.grid]]
        key = "tuning.kappa_g_max"
        values = [1.0, 4.0]
    """))
    spec = load_spec(path)
    g = plan(spec).groups[0]
    np.testing.assert_array_equal(np.asarray(g.params.kappa_g_max), [1.0, 4.0, 1.0, 4.0])
    np.testing.assert_array_equal(np.asarray(g.params.kappa_g)[:, 0], [0.5, 0.5, 3.0, 3.0])


def test_random_axis_is_reproducible_and_seeded(tmp_path):
    body = HEAD + 'seed = {seed}\n[sweep.random]\nn = 5\n"gains.kappa_f" = {{ loguniform = [0.1, 10.0] }}\n'
    a = load_spec(_spec(tmp_path, body.format(seed=1))).axes[0].points
    b = load_spec(_spec(tmp_path, body.format(seed=1))).axes[0].points
    c = load_spec(_spec(tmp_path, body.format(seed=2))).axes[0].points
    assert a == b and a != c
    assert all(0.1 <= v[0] <= 10.0 for v in a)


def test_inline_base_and_digest_changes_with_the_spec(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('[sweep]\nseeds = 2\n[base.scenario]\nduration = 1.0\n')
    d1 = load_spec(path).digest()
    path.write_text('[sweep]\nseeds = 3\n[base.scenario]\nduration = 1.0\n')
    assert load_spec(path).digest() != d1


@pytest.mark.parametrize(
    "text,key,value",
    [("gains.kappa_g=0.5", "gains.kappa_g", 0.5), ("attack[0].bias=[1, 2]", "attack[0].bias", [1, 2]),
     ("scenario.mode=cl", "scenario.mode", "cl"), ('scenario.mode="cl_gain"', "scenario.mode", "cl_gain"),
     ("scenario.n_agents=8", "scenario.n_agents", 8)],
)
def test_overrides_parse_as_toml_values(text, key, value):
    assert parse_override(text) == (key, value)


@pytest.mark.parametrize("text,field,phrase", [
    ("gains.kappa_g", "gains.kappa_g", "is not KEY=VALUE"),
    ("gains.kapa_g=1", "gains.kapa_g", "did you mean 'gains.kappa_g'?"),
    ("attack.delta=2", "attack.delta", "'attack[0].delta'"),
])
def test_bad_overrides_are_refused(text, field, phrase):
    """The error names the override's key (not the word "override") and says what would work."""
    with pytest.raises(SweepError) as info:
        parse_override(text)
    assert info.value.field == field
    assert phrase in info.value.message


def test_noise_modes_are_one_vocabulary_and_old_spec_hashes_hold(tmp_path):
    """Every mode of ``jaxtvfc.noise.NOISE_MODES`` is a spec's ``noise`` (the names the engine
    takes, ``common`` included); a spec's hash is the one it had before the vocabulary was unified
    (digests computed at commit 6121fda), so existing run directories resume."""
    from jaxtvfc.engine import NOISE_MODES
    from jaxtvfc.sweep.spec import DEFAULT_METRICS

    assert NOISE_MODES == ("common", "independent", "hash")
    golden = {"common": "5531cf8a9ed02c13", "independent": "00dbef6406b076fd"}
    for mode in NOISE_MODES:
        body = (f'[sweep]\nbase = "base.toml"\nseeds = 2\nnoise = "{mode}"\n'
                '[[sweep.grid]]\nkey = "gains.kappa_g"\nvalues = [0.5, 1.0]\n')
        (tmp_path / mode).mkdir()
        spec = load_spec(_spec(tmp_path / mode, body, base=BASE))  # the base the golden digests were taken on
        assert spec.noise == mode
        assert spec.metrics == DEFAULT_METRICS
        if mode in golden:
            assert spec.digest() == golden[mode]


def test_metric_names_come_from_summary(tmp_path):
    """A spec may ask for every scalar of ``Summary`` and the per-agent metrics a table holds (the
    one derivation, ``jaxtvfc.tables``), not for per-agent fields without a table rule."""
    from jaxtvfc import tables
    from jaxtvfc.metrics import Summary
    from jaxtvfc.sweep import store
    from jaxtvfc.sweep.spec import METRICS

    from jaxtvfc import stability

    assert set(METRICS) == set(tables.SUMMARY_SCALARS) | set(store.AGENT_METRICS) | set(stability.SWEEP_COLUMNS)
    assert list(METRICS) == [f for f in Summary._fields if f in METRICS] + list(stability.SWEEP_COLUMNS)
    spec = load_spec(_spec(tmp_path, HEAD + 'metrics = ["mean_index_window", "attack_onset", "detected"]\n'))
    assert spec.metrics == ("mean_index_window", "attack_onset", "detected")
    unhandled = [f for f in tables.SUMMARY_PER_AGENT if f not in store.AGENT_METRICS]
    for name in unhandled[:1]:
        with pytest.raises(SweepError, match="unknown metric"):
            load_spec(_spec(tmp_path, HEAD + f'metrics = ["{name}"]\n'))


# --- the planner against building every variant ----------------------------------------------------

def _tiny_base(member: str, **drop) -> dict:
    """A tiny member's sections as a base document (tests/tiny.py: its Config is the family's)."""
    from tests import tiny

    doc = tiny.sections(member)
    for section, keys in drop.items():
        for k in keys:
            doc[section].pop(k, None)
    return doc


FAMILY = {
    # every derived default from swept numbers: kappa_g_max <- kappa_g, det_threshold <- alpha,
    # P0 <- R_gps, x0/v0 = h(0) <- the motion and the formation, xhat0 <- x0, x0 <- the offset;
    # attack rows that move (attack[0].agent) beside another table's numbers
    "derived": (dict(member="2d_cl_gain_gen", drop=dict(tuning=("kappa_g_max",), estimator=("P0",))), textwrap.dedent("""
        [[sweep.grid]]
        key = "gains.kappa_g"
        values = [1.0, [2.0, 1.5, 2.0, 3.5]]
        [[sweep.zip]]
        keys = ["attack[0].agent", "attack[1].bias"]
        values = [[1, [-0.4, 0.2]], [2, [0.3, 0.1]]]
        [sweep.random]
        n = 3
        "detector.alpha" = { loguniform = [1e-4, 1e-2] }
        "estimator.R_gps" = { uniform = [2e-7, 4e-7] }
        "trajectory.period" = { uniform = [4.0, 8.0] }
        "trajectory.center" = { choice = [[0.0, 0.0], [0.5, -0.25]] }
        "formation.size" = { uniform = [0.5, 1.5] }
        "initial.offset" = { choice = [[0.0, 0.0], [0.01, 0.02]] }
    """)),
    # keys that change the structure: the mode (one group each) and random graphs of one N
    # (merged, masked on the complete graph), numbers crossed with them
    "structure": (dict(member="2d_none_iso_real", drop=dict(graph=("chords", "weights"))), textwrap.dedent("""
        [sweep.set]
        "graph.kind" = "random"
        "graph.p" = 0.6
        "formation.keyframes" = [{ shape = "line", leave = 0.2 }, { shape = "line", reach = 0.3 }]
        [[sweep.grid]]
        key = "scenario.mode"
        values = ["none", "cl"]
        [[sweep.grid]]
        key = "graph.seed"
        range = [0, 3]
        [[sweep.grid]]
        key = "attack[0].t_start"
        values = [0.05, 0.1]
    """)),
    # plug-in numbers: an attack kind's own numbers (on agent 3's row), beside built-in ones
    "plugins": (dict(member="2d_cl_gain_iso"), textwrap.dedent("""
        [sweep.set]
        "attack[1].kind" = "sweep_spec_sway"
        [[sweep.grid]]
        key = "attack[1].sway_period"
        values = [0.2, 0.4]
        [sweep.random]
        n = 3
        "attack[1].sway_amplitude" = { uniform = [0.002, 0.01] }
        "attack[0].delta" = { uniform = [1.1, 1.5] }
    """)),
}


def _register_sway() -> None:
    """A plug-in attack kind of this file's own (``examples/plugins/oscillating.py``'s sway under
    other names, so that the example plug-ins' registrations in tests/test_extend.py are untouched)."""
    import jax.numpy as jnp

    from jaxtvfc import extend, kinds

    class Sway:
        name = "sweep_spec_sway"
        numbers = (extend.Number("sway_amplitude", 0.0, "amplitude", unit="m", lo=0.0),
                   extend.Number("sway_period", 5.0, "period", unit="s", lo=0.0, lo_open=True))

        @staticmethod
        def init(cfg, p):
            return ()

        @staticmethod
        def step(cfg, p, state, inp):
            bias = p.sway_amplitude * jnp.sin(2.0 * jnp.pi * (inp.t - p.attack_t_start) / p.sway_period)
            return state, inp.reading + bias[:, None]

    if Sway.name not in kinds.ATTACKS:
        extend.register(Sway)


def _family_spec(tmp_path: Path, name: str, extra: str = "") -> Path:
    from jaxtvfc.sweep.store import toml_dumps

    how, body = FAMILY[name]
    doc = {"sweep": {"name": name}, "base": _tiny_base(how["member"], **how.get("drop", {}))}
    if name == "plugins":
        _register_sway()
    head = ""
    path = tmp_path / f"{name}.toml"
    path.write_text(head + toml_dumps(doc) + body + extra)
    return path


def _variant_reference(spec, v: int):
    """``build_scenario`` of variant v's document, written as TOML and read back (what a user
    running that one scenario would load)."""
    import tomllib

    from jaxtvfc.sweep import point_indices
    from jaxtvfc.sweep.store import toml_dumps

    doc = variant_document(spec, tuple(int(i) for i in point_indices(spec)[v]))
    return build_scenario(tomllib.loads(toml_dumps(doc)), host=True)


@pytest.mark.parametrize("name", list(FAMILY))
def test_plan_rows_are_build_scenario_of_every_variant_bit_for_bit(tmp_path, name):
    """Row i of its group, every leaf, bit for bit (``array_equal`` on the same dtype), equals the
    variant's own build, for every variant; the leaves marked as varying are those that vary."""
    spec = load_spec(_family_spec(tmp_path, name))
    p = plan(spec)
    assert sum(g.size for g in p.groups) == spec.n_variants
    seen_varying = set()
    for g in p.groups:
        for b, v in enumerate(g.variants):
            ref = _variant_reference(spec, int(v))
            cfg = ref.config
            if g.config != cfg:  # a merged topology: the reference on the complete graph
                from jaxtvfc import graph

                cfg, ref_params = graph.as_masked(cfg, ref.params)
                ref = ref._replace(config=cfg, params=ref_params)
            assert g.config == ref.config, f"variant {v}"
            for leaf in Params._fields:
                arr = np.asarray(getattr(g.params, leaf))
                got = arr[b] if leaf in g.varying else arr
                want = np.asarray(getattr(ref.params, leaf))
                assert got.dtype == want.dtype and np.array_equal(got, want), f"{name}: {leaf}, variant {v}"
        seen_varying |= set(g.varying)
    expected = {"derived": {"kappa_g", "kappa_g_max", "det_alpha", "det_threshold", "R_gps", "P0", "traj_omega",
                            "traj_center", "formation_offsets", "x0", "v0", "xhat0", "attack_on", "attack_bias"},
                "structure": {"edge_weights", "attack_t_start"},
                "plugins": {"plugin_numbers", "attack_scale"}}[name]
    assert expected <= seen_varying, expected - seen_varying


COMBINED = [
    # (family, axes added, the rule): every point builds alone; one combination breaks the rule
    ("derived", '[[sweep.grid]]\nkey = "attack[0].t_end"\nvalues = [0.22, 0.06]\n'
                '[[sweep.grid]]\nkey = "attack[0].t_start"\nvalues = [0.05, 0.1]\n', "t_end"),
    ("structure", '[[sweep.grid]]\nkey = "formation.keyframes[0].leave"\nvalues = [0.2, 0.28]\n'
                  '[[sweep.grid]]\nkey = "formation.keyframes[1].reach"\nvalues = [0.3, 0.25]\n', "formation"),
    ("derived", '[[sweep.grid]]\nkey = "initial.x0"\nvalues = [[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]]\n'
                '[[sweep.grid]]\nkey = "metrics.recover_eps"\nvalues = [1e-3, 2e-3]\n', None),
    ("structure", '[[sweep.zip]]\nkeys = ["attack[1].kind", "attack[1].delta"]\nvalues = [["hybrid", 1.3], '
                  '["additive", 1.0]]\n[[sweep.grid]]\nkey = "attack[1].bias"\nvalues = [[0.5, 0.0], [0.0, 0.0]]\n',
     "bias"),
]


@pytest.mark.parametrize("name,extra,rule", COMBINED, ids=["window", "keyframes", "given-x0", "kind-numbers"])
def test_a_combination_is_refused_as_its_own_build_refuses_it(tmp_path, name, extra, rule):
    """The plan and the variants' own builds agree on which variants are valid: every variant
    builds and the plan has them all, or the plan refuses naming the first variant that does not
    build, with its error."""
    from jaxtvfc.errors import ScenarioError

    body = FAMILY[name][1]
    if "[sweep.random]" in body and "[[sweep" in extra:  # TOML: arrays of tables before the random table
        head, _, tail = body.partition("[sweep.random]")
        FAMILY_extra = head + extra + "[sweep.random]" + tail
        path = tmp_path / "x.toml"
        _family_spec(tmp_path, name)
        text = (tmp_path / f"{name}.toml").read_text().replace(body, FAMILY_extra)
        path.write_text(text)
    else:
        path = _family_spec(tmp_path, name, extra)
    spec = load_spec(path)
    bad = None
    for v in range(spec.n_variants):
        try:
            _variant_reference(spec, v)
        except ScenarioError as err:
            bad = (v, err)
            break
    if bad is None:
        assert rule is None
        assert sum(g.size for g in plan(spec).groups) == spec.n_variants
        return
    with pytest.raises(SweepError) as info:
        plan(spec)
    v, err = bad
    assert rule is not None and rule in err.field
    assert f"variant {v}: " in info.value.message and err.message in info.value.message, (info.value, err)
