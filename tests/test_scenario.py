"""Scenario files (``jaxtvfc.scenario``) and the containers they build (``jaxtvfc.config``).

* a TOML round trip: a file with non-default values in every section loads into the right
  Config / Params leaves (1-based agents -> 0-based arrays, scalar/list/matrix forms);
* the schema's documented defaults (``docs/scenario.md``) and the demo file load;
* a bad-input table: each malformed file raises :class:`jaxtvfc.ScenarioError` (or its
  ``GraphError``) naming the field, eagerly, with no JAX frame in the traceback; the CLI maps it to
  ``ERROR: ...`` and exit code 2;
* :class:`Config` hashing / validation and ``default_params`` / ``with_params`` override errors.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import textwrap
import traceback
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxtvfc
from jaxtvfc import graph, trajectories
from jaxtvfc.config import Config, Mode, Trajectory
from jaxtvfc.defaults import default_params
from jaxtvfc.errors import GraphError, ScenarioError

REPO = Path(__file__).resolve().parents[1]
# Frames under jax/ or jaxlib/ (not jaxtyping/, whose runtime checks wrap calls in the tests).
JAX_DIRS = tuple(str(Path(m.__file__).resolve().parent) + os.sep for m in (jax, jax.lib))

FULL_TOML = """
[scenario]
name = "roundtrip"
description = "every section set"
n_agents = 5
dim = 3
duration = 12.5
dt = 0.005
mode = "cl"
isotropic_filter = false
noise = false
reference_twin = false
record_every = 4
seed = 42

[graph]
kind = "ring"
weights = [1.0, 2.0, 3.0, 4.0, 5.0]

[gains]
kappa_f = 1.5
kappa_g = [0.5, 1.0, 1.5, 2.0, 2.5]
sigma = [1.0, 2.0, 3.0]

[trajectory]
kind = "circle"
center = [1.0, 2.0, 3.0]
amplitude = 0.5
period = 20.0

[formation]
size = 2.0
keyframes = [
  { shape = "hexagon", reach = 0.0, leave = 4.0 },
  { shape = "line", reach = 6.0 },
]
z_wave_amp = 0.15
z_wave_omega = 0.157

[[attack]]
agent = 2
kind = "hybrid"
t_start = 3.0
t_end = 9.0
delta = 2.0
bias = [-2.0, -2.0, 0.5]

[[attack]]
agent = 5
kind = "ramp"
t_start = 4.0
rate = [0.1, 0.0, 0.0]
c_a = 0.25

[noise]
gps = [1e-3, 2e-3, 3e-3]
rel = 4e-4
vel = 0.01
relvel = 0.002

[estimator]
Q = [[4e-4, 1e-5, 0.0], [1e-5, 4e-4, 0.0], [0.0, 0.0, 9e-4]]
R_gps = [1e-6, 2e-6, 3e-6]
R_rel = 2.5e-7
chi = 7.5
velocity_blend = 0.5

[tuning]
gamma = 0.7
sigma_beta = 2.0
chi_beta = 0.25
kappa_g_max = 0.4
t_tune = 5.0

[index]
vartheta = 8.0
alpha = 3.0

[metrics]
recover_eps = 0.002
window = [3.0, 10.0]
divergence_bound = 500.0
attack_xi_nominal = 0.0

[initial]
x0 = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 0.0], [4.0, 0.0, 0.0]]
v0 = [[0.1, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.2]]
offset = [0.0, 0.0, 1.0]

[realism]
sense_every = 2
command_every = 3
latency_steps = 1
u_max = 5.0
actuator_tau = 0.05
"""


def _write(tmp_path: Path, text: str, name="s.toml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def _np(x):
    return np.asarray(x, dtype=np.float64)


def test_toml_round_trip(tmp_path):
    sc = jaxtvfc.load_scenario(_write(tmp_path, FULL_TOML))
    cfg, p = sc.config, sc.params
    assert (sc.name, sc.seed, sc.description) == ("roundtrip", 42, "every section set")
    assert cfg == Config(
        n_agents=5,
        dim=3,
        duration=12.5,
        dt=0.005,
        edges=graph.ring(5),
        mode=Mode.CL,
        trajectory=Trajectory.CIRCLE,
        isotropic_filter=False,
        noise=False,
        reference_twin=False,
        record_every=4,
        sense_every=2,
        command_every=3,
        latency_steps=1,
    )
    assert cfg.n_steps == 2500
    assert all(leaf.dtype == jnp.float64 for leaf in p)
    # Graph: weights follow cfg.edges order.
    np.testing.assert_array_equal(_np(p.edge_weights), [1, 2, 3, 4, 5])
    # Gains: scalar, per-agent list, diagonal list -> matrix.
    assert float(p.kappa_f) == 1.5
    np.testing.assert_array_equal(_np(p.kappa_g), [0.5, 1.0, 1.5, 2.0, 2.5])
    np.testing.assert_array_equal(_np(p.sigma), np.broadcast_to(np.diag([1.0, 2.0, 3.0]), (5, 3, 3)))
    # Trajectory: scalar amplitude broadcast, period -> omega.
    np.testing.assert_array_equal(_np(p.traj_center), [1, 2, 3])
    np.testing.assert_array_equal(_np(p.traj_amplitude), [0.5, 0.5, 0.5])
    assert float(p.traj_omega) == pytest.approx(2 * math.pi / 20.0, rel=1e-15)
    # Formation: two keyframes of the named shapes at size 2, reach/leave windows.
    np.testing.assert_allclose(_np(p.formation_offsets[0]), trajectories.shape_offsets("hexagon", 5, 3, 2.0))
    np.testing.assert_allclose(_np(p.formation_offsets[1]), trajectories.shape_offsets("line", 5, 3, 2.0))
    np.testing.assert_array_equal(_np(p.formation_times), [[0.0, 4.0], [6.0, 1e9]])
    assert (float(p.z_wave_amp), float(p.z_wave_omega)) == (0.15, 0.157)
    # Attacks: agents 2 and 5 (1-based) -> rows 1 and 4.
    np.testing.assert_array_equal(_np(p.attack_on), [0, 1, 0, 0, 1])
    np.testing.assert_array_equal(_np(p.attack_t_start)[[1, 4]], [3.0, 4.0])
    np.testing.assert_array_equal(_np(p.attack_t_end)[[1, 4]], [9.0, 1e9])  # no t_end: never ends
    np.testing.assert_array_equal(_np(p.attack_scale), [1, 2, 1, 1, 1])
    np.testing.assert_array_equal(_np(p.attack_bias)[1], [-2.0, -2.0, 0.5])
    np.testing.assert_array_equal(_np(p.attack_bias)[[0, 2, 3, 4]], 0.0)
    np.testing.assert_array_equal(_np(p.attack_rate)[4], [0.1, 0.0, 0.0])
    np.testing.assert_array_equal(_np(p.attack_ca), [0, 0, 0, 0, 0.25])
    # Noise: vector and scalars per axis.
    np.testing.assert_array_equal(_np(p.noise_gps), [1e-3, 2e-3, 3e-3])
    np.testing.assert_array_equal(_np(p.noise_rel), [4e-4] * 3)
    np.testing.assert_array_equal(_np(p.noise_vel), [0.01] * 3)
    np.testing.assert_array_equal(_np(p.noise_relvel), [0.002] * 3)
    # Estimator: full matrix, diagonal, scalar * I; P0 defaults to R_gps.
    np.testing.assert_array_equal(_np(p.Q), [[4e-4, 1e-5, 0], [1e-5, 4e-4, 0], [0, 0, 9e-4]])
    np.testing.assert_array_equal(_np(p.R_gps), np.diag([1e-6, 2e-6, 3e-6]))
    np.testing.assert_array_equal(_np(p.R_rel), 2.5e-7 * np.eye(3))
    np.testing.assert_array_equal(_np(p.P0), _np(p.R_gps))
    assert (float(p.chi), float(p.velocity_blend)) == (7.5, 0.5)
    assert (float(p.gamma), float(p.sigma_beta), float(p.chi_beta)) == (0.7, 2.0, 0.25)
    assert (float(p.kappa_g_max), float(p.t_tune)) == (0.4, 5.0)
    assert (float(p.vartheta), float(p.alpha)) == (8.0, 3.0)
    assert (float(p.recover_eps), float(p.divergence_bound), float(p.attack_xi_nominal)) == (
        0.002,
        500.0,
        0.0,
    )
    np.testing.assert_array_equal(_np(p.window), [3.0, 10.0])
    assert (float(p.u_max), float(p.actuator_tau)) == (5.0, 0.05)
    # Initial state: x0 plus offset; xhat0 defaults to the (offset) x0.
    x0 = np.array([[i, 0.0, 1.0] for i in range(5)])
    np.testing.assert_array_equal(_np(p.x0), x0)
    np.testing.assert_array_equal(_np(p.xhat0), x0)
    np.testing.assert_array_equal(_np(p.v0)[[0, 4]], [[0.1, 0, 0], [0, 0, 0.2]])


def test_defaults_follow_the_documented_choices():
    """An empty scenario: the paper's simulation section plus the choices in docs/scenario.md."""
    sc = jaxtvfc.make_scenario()
    cfg, p = sc.config, sc.params
    assert (cfg.n_agents, cfg.dim, cfg.duration, cfg.dt, cfg.mode) == (6, 2, 60.0, 0.01, Mode.NONE)
    assert cfg.edges == graph.ring_with_chords(6) and (0, 3) not in cfg.edges  # agents 1, 4 apart
    assert cfg.isotropic_filter and cfg.noise and cfg.reference_twin and cfg.record_every == 10
    assert float(p.kappa_f) == 2.0
    np.testing.assert_array_equal(_np(p.kappa_g), 2.0)
    np.testing.assert_array_equal(_np(p.sigma), np.broadcast_to(np.eye(2), (6, 2, 2)))  # one sigma_fi per agent
    np.testing.assert_array_equal(_np(p.edge_weights), 1.0)
    np.testing.assert_array_equal(_np(p.attack_on), 0.0)
    np.testing.assert_allclose(_np(p.Q), 0.02**2 * np.eye(2), rtol=1e-15)
    np.testing.assert_allclose(_np(p.R_gps), (5e-4) ** 2 * np.eye(2), rtol=1e-15)
    np.testing.assert_array_equal(_np(p.P0), _np(p.R_gps))
    assert float(p.velocity_blend) == 0.0 and float(p.attack_xi_nominal) == 1.0
    assert (float(p.chi), float(p.vartheta), float(p.alpha)) == (5.0, 10.0, 5.0)
    assert (float(p.gamma), float(p.sigma_beta), float(p.chi_beta), float(p.t_tune)) == (1.0, 3.0, 0.5, 10.0)
    assert float(p.kappa_g_max) == 2.0  # = max kappa_g
    np.testing.assert_allclose(_np(p.formation_offsets[0]), trajectories.shape_offsets("hexagon", 6, 2, 1.0))
    # Assumption 5: start on the desired trajectory, at the desired velocity; xhat0 = x0.
    h0, hd0, _ = trajectories.desired(cfg, p, 0.0)
    np.testing.assert_allclose(_np(p.x0), _np(h0), atol=1e-15)
    np.testing.assert_allclose(_np(p.v0), _np(hd0), atol=1e-15)
    np.testing.assert_array_equal(_np(p.xhat0), _np(p.x0))
    # The default centre is the simulation section's lemniscate.
    t = 4.0
    c = math.cos(2 * math.pi * t / 15) - 3
    want = [-5 * math.sin(2 * math.pi * t / 15) / (2 * c), -12 * math.cos(math.pi * t / 15) / (5 * c)]
    np.testing.assert_allclose(_np(trajectories.center_position(cfg, p, t)), want, rtol=1e-13)


def test_make_scenario_equals_load_scenario(tmp_path):
    text = """
    [scenario]
    n_agents = 4
    mode = "gain"
    [graph]
    kind = "star"
    center = 3
    [[attack]]
    agent = 4
    kind = "unstable"
    c_a = 0.8
    """
    a = jaxtvfc.load_scenario(_write(tmp_path, text, "star4.toml"))
    b = jaxtvfc.make_scenario(
        scenario={"n_agents": 4, "mode": "gain"},
        graph={"kind": "star", "center": 3},
        attack=[{"agent": 4, "kind": "unstable", "c_a": 0.8}],
    )
    assert a.config == b.config and a.config.edges == graph.star(4, 2)
    assert a.name == "star4" and b.name == "scenario"  # a file's name defaults to its stem
    for x, y in zip(a.params, b.params):
        np.testing.assert_array_equal(_np(x), _np(y))
    np.testing.assert_array_equal(_np(a.params.attack_ca), [0, 0, 0, 0.8])


def test_demo_example_loads():
    sc = jaxtvfc.load_scenario(REPO / "sweeps" / "examples" / "demo.toml")
    cfg, p = sc.config, sc.params
    assert (cfg.dim, cfg.n_agents, cfg.mode) == (2, 6, Mode.CL_GAIN)
    assert (0, 3) not in cfg.edges
    np.testing.assert_array_equal(_np(p.attack_on), [1, 0, 0, 1, 0, 0])
    np.testing.assert_array_equal(_np(p.attack_t_start)[[0, 3]], [15.0, 25.0])
    np.testing.assert_array_equal(_np(p.attack_t_end)[[0, 3]], [30.0, 40.0])
    assert float(p.attack_scale[0]) == 2.0 and float(p.attack_ca[0]) == 0.0
    np.testing.assert_array_equal(_np(p.attack_bias[0]), [-2.0, -2.0])
    assert float(p.attack_scale[3]) == 1.0 and float(p.attack_ca[3]) > 0
    np.testing.assert_array_equal(_np(p.attack_bias[3]), [0.0, 0.0])


@pytest.mark.parametrize("n_agents", [3, 4, 5])
def test_default_graph_works_below_six_agents(n_agents):
    """The default chords 2-6 and 3-5 are for N = 6; smaller teams keep the ring and the chords that fit."""
    cfg = jaxtvfc.make_scenario(scenario={"n_agents": n_agents}).config
    want = set(graph.ring(n_agents)) | ({(2, 4)} if n_agents == 5 else set())
    assert set(cfg.edges) == want
    with pytest.raises(ScenarioError) as info:  # an explicit out-of-range chord is still an error
        jaxtvfc.make_scenario(scenario={"n_agents": n_agents}, graph={"chords": [[2, 6]]})
    assert info.value.field == "graph.chords"


def _doc() -> str:
    return (REPO / "docs" / "scenario.md").read_text()


def test_docs_example_is_the_demo_file():
    doc = _doc()
    block = doc.split("## Complete annotated example", 1)[1].split("```toml\n", 1)[1].split("```", 1)[0]
    assert block == (REPO / "sweeps" / "examples" / "demo.toml").read_text()


def test_docs_cover_every_schema_section_and_key():
    from jaxtvfc.scenario import _PLUGIN_KEYS, SCHEMA  # a loaded plug-in's numbers: documented by the plug-in

    doc = _doc()
    sections = doc.split("\n## ")
    for section, keys in SCHEMA.items():
        header = f"`[[{section}]]`" if section == "attack" else f"`[{section}]`"
        body = [s for s in sections if s.startswith(header)]
        assert body, f"docs/scenario.md has no section {header}"
        for key, d in keys.items():
            if d.key not in _PLUGIN_KEYS:
                assert f"| `{key}` |" in body[0], f"{section}.{key} is not documented"


def test_toml_infinite_t_end_and_u_max_are_allowed(tmp_path):
    sc = jaxtvfc.load_scenario(
        _write(
            tmp_path,
            """
    [[attack]]
    agent = 1
    bias = [1.0, 0.0]
    t_end = inf
    [realism]
    u_max = inf
    """,
        )
    )
    assert float(sc.params.attack_t_end[0]) == 1e9 and math.isinf(float(sc.params.u_max))


# --- the bad-input table ----------------------------------------------------------------------------------

ISO_OFF = "[scenario]\nisotropic_filter = false\n"

BAD = [
    # (id, TOML text, expected .field, a phrase the message must contain)
    (
        "disconnected-graph",
        "[graph]\nkind = 'explicit'\nedges = [[1, 2], [2, 3], [4, 5], [5, 6]]\n",
        "graph.edges",
        "disconnected",
    ),
    ("N<3", "[scenario]\nn_agents = 2\n", "scenario.n_agents", ">= 3"),
    ("N-not-int", "[scenario]\nn_agents = 6.0\n", "scenario.n_agents", "integer"),
    ("dim-4", "[scenario]\ndim = 4\n", "scenario.dim", "2 or 3"),
    (
        "bias-length",
        "[[attack]]\nagent = 1\nkind = 'additive'\nbias = [1.0, 2.0, 3.0]\n",
        "attack[0].bias",
        "list of 2",
    ),
    ("kappa_g-length", "[gains]\nkappa_g = [2.0, 2.0, 2.0]\n", "gains.kappa_g", "list of 6"),
    ("x0-length", "[initial]\nx0 = [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]\n", "initial.x0", "6 x 2"),
    ("x0-row-length", "[initial]\nx0 = [[0.0, 0.0, 0.0]]\n", "initial.x0", "6 x 2"),
    ("negative-kappa_f", "[gains]\nkappa_f = -1.0\n", "gains.kappa_f", ">= 0"),
    ("negative-kappa_g", "[gains]\nkappa_g = [2, 2, -2, 2, 2, 2]\n", "gains.kappa_g[2]", ">= 0"),
    ("negative-weight", "[graph]\nweights = -1.0\n", "graph.weights", ">= 0"),
    ("masked-disconnected", "[graph]\nkind = 'path'\nweights = [1, 0, 1, 1, 1]\n", "graph.weights", "disconnected"),
    ("negative-c_a", "[[attack]]\nagent = 4\nkind = 'unstable'\nc_a = -5.0\n", "attack[0].c_a", ">= 0"),
    ("negative-gps-noise", "[noise]\ngps = -1e-3\n", "noise.gps", ">= 0"),
    ("negative-vel-noise", "[noise]\nvel = [0.02, -0.02]\n", "noise.vel[1]", ">= 0"),
    ("negative-Q", "[estimator]\nQ = -1e-4\n", "estimator.Q", ">= 0"),
    ("t_end<=t_start", "[[attack]]\nagent = 1\nt_start = 20.0\nt_end = 20.0\n", "attack[0].t_end", "t_start"),
    ("t_end<t_start", "[[attack]]\nagent = 1\nt_start = 20.0\nt_end = 5.0\n", "attack[0].t_end", "t_start"),
    ("unknown-attack-kind", "[[attack]]\nagent = 1\nkind = 'laser'\n", "attack[0].kind", "additive, hybrid"),
    ("unknown-mode", "[scenario]\nmode = 'resilient'\n", "scenario.mode", "'cl_gain'"),
    ("unknown-trajectory", "[trajectory]\nkind = 'spiral'\n", "trajectory.kind", "'lemniscate'"),
    ("unknown-graph-kind", "[graph]\nkind = 'hypercube'\n", "graph.kind", "ring_with_chords"),
    (
        "unknown-shape",
        "[formation]\nkeyframes = [{shape = 'blob'}]\n",
        "formation.keyframes[0].shape",
        "hexagon",
    ),
    ("unknown-section", "[gainz]\nkappa_f = 1.0\n", "gainz", "unknown section"),
    ("unknown-key", "[gains]\nkappa_x = 1.0\n", "gains.kappa_x", "unknown key"),
    ("unknown-attack-key", "[[attack]]\nagent = 1\ndelai = 3.0\n", "attack[0].delai", "unknown key"),
    ("nan-gain", "[gains]\nkappa_f = nan\n", "gains.kappa_f", "finite"),
    ("inf-noise", "[noise]\ngps = inf\n", "noise.gps", "finite"),
    ("nan-delta", "[[attack]]\nagent = 1\nkind = 'hybrid'\ndelta = nan\n", "attack[0].delta", "finite"),
    ("inf-bias", "[[attack]]\nagent = 1\nbias = [-inf, 0.0]\n", "attack[0].bias[0]", "finite"),
    ("inf-t_start", "[[attack]]\nagent = 1\nt_start = inf\n", "attack[0].t_start", "finite"),
    (
        "nan-x0",
        "[initial]\nx0 = [[nan, 0.0], [1, 0], [2, 0], [3, 0], [4, 0], [5, 0]]\n",
        "initial.x0[0][0]",
        "finite",
    ),
    ("nan-duration", "[scenario]\nduration = nan\n", "scenario.duration", "finite"),
    ("agent-0", "[[attack]]\nagent = 0\n", "attack[0].agent", "1..6"),
    ("agent-7", "[[attack]]\nagent = 7\n", "attack[0].agent", "1..6"),
    (
        "edge-agent-out-of-range",
        "[graph]\nkind = 'explicit'\nedges = [[1, 2], [2, 9]]\n",
        "graph.edges",
        "1..6",
    ),
    (
        "duplicate-attacked-agent",
        "[[attack]]\nagent = 1\nbias = 1.0\n[[attack]]\nagent = 1\nkind = 'hybrid'\n",
        "attack[1].agent",
        "twice",
    ),
    (
        "non-symmetric-R",
        ISO_OFF + "[estimator]\nR_gps = [[1e-6, 1e-7], [0.0, 1e-6]]\n",
        "estimator.R_gps",
        "symmetric",
    ),
    (
        "indefinite-R",
        ISO_OFF + "[estimator]\nR_gps = [[1e-6, 2e-6], [2e-6, 1e-6]]\n",
        "estimator.R_gps",
        "positive definite",
    ),
    (
        "indefinite-R_rel",
        ISO_OFF + "[estimator]\nR_rel = [[1e-6, 0.0], [0.0, -1e-6]]\n",
        "estimator.R_rel",
        "positive definite",
    ),
    ("non-isotropic-Q", "[estimator]\nQ = [4e-4, 1e-4]\n", "estimator.Q", "isotropic_filter"),
    (
        "non-boolean-flag",
        "[scenario]\nisotropic_filter = 'no'\n",
        "scenario.isotropic_filter",
        "true or false",
    ),
    ("string-number", "[gains]\nkappa_f = '2'\n", "gains.kappa_f", "number"),
    ("velocity_blend>1", "[estimator]\nvelocity_blend = 2.0\n", "estimator.velocity_blend", "[0, 1]"),
    ("chi_beta-0", "[tuning]\nchi_beta = 0.0\n", "tuning.chi_beta", "(0, 1]"),
    ("window-reversed", "[metrics]\nwindow = [40.0, 15.0]\n", "metrics.window", "t0 < t1"),
    ("dt-zero", "[scenario]\ndt = 0.0\n", "scenario.dt", "> 0"),
]


def _assert_clean(err: BaseException):
    """Our own error type, raised host-side: no frame of the chain lies inside JAX."""
    assert type(err) in (ScenarioError, GraphError), f"{type(err).__name__}: {err}"
    e = err
    while e is not None:
        for frame in traceback.extract_tb(e.__traceback__):
            assert not frame.filename.startswith(JAX_DIRS), f"JAX frame in traceback: {frame}"
        e = e.__cause__ or (None if e.__suppress_context__ else e.__context__)


@pytest.mark.parametrize("name,text,field,phrase", BAD, ids=[b[0] for b in BAD])
def test_bad_input_raises_scenario_error_naming_the_field(tmp_path, name, text, field, phrase):
    del name
    path = _write(tmp_path, text)
    with pytest.raises(ScenarioError) as info:
        jaxtvfc.load_scenario(path)
    err = info.value
    _assert_clean(err)
    assert err.field == field, str(err)
    assert phrase in err.message, err.message
    assert str(err).startswith(f"{field}: ")


def test_disconnected_graph_is_a_graph_error_naming_components(tmp_path):
    with pytest.raises(GraphError, match=r"components \(1-based\): \[\[1, 2, 3\], \[4, 5, 6\]\]"):
        jaxtvfc.load_scenario(_write(tmp_path, BAD[0][1]))


def test_bad_toml_syntax_and_missing_file(tmp_path):
    path = _write(tmp_path, "[scenario\nn_agents = 6\n", "broken.toml")
    with pytest.raises(ScenarioError, match="TOML syntax error") as info:
        jaxtvfc.load_scenario(path)
    assert info.value.field == str(path)
    _assert_clean(info.value)
    missing = tmp_path / "nope.toml"
    with pytest.raises(ScenarioError, match="cannot read scenario file") as info:
        jaxtvfc.load_scenario(missing)
    assert info.value.field == str(missing)
    _assert_clean(info.value)


def test_cli_run_bad_file_exits_2_with_error_naming_field(tmp_path):
    bad = _write(tmp_path, "[gains]\nkappa_f = -1.0\n", "bad.toml")
    out = tmp_path / "d"
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    # The installed console script when there is one (its entry point), else ``python -m``.
    exe = shutil.which("jaxtvfc")
    cmd = [exe] if exe else [sys.executable, "-m", "jaxtvfc"]
    proc = subprocess.run(
        [*cmd, "run", str(bad), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
        env=env,
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("ERROR: gains.kappa_f"), proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists(), "a failed run must not leave an output directory"


# --- Config and default_params -----------------------------------------------------------------------------


def test_equal_configs_hash_equal_and_do_not_recompile():
    a = Config(n_agents=6, edges=graph.ring(6), mode="cl")
    # A separately built, equal edge tuple and the enum instead of its string.
    b = Config(n_agents=6, edges=tuple((int(i), int(j)) for i, j in graph.ring(6)), mode=Mode.CL)
    assert a == b and hash(a) == hash(b) and a is not b
    assert a.mode is Mode.CL and b.mode is Mode.CL  # the string is normalised to the enum
    c = a.replace(mode="cl_gain")
    assert c != a and c.mode is Mode.CL_GAIN
    traces = []

    def f(x, cfg):
        traces.append(cfg)
        return x * cfg.n_agents

    g = jax.jit(f, static_argnames="cfg")
    g(jnp.float64(1.0), cfg=a)
    g(jnp.float64(2.0), cfg=b)
    assert len(traces) == 1, "an equal Config must hit the jit cache"
    g(jnp.float64(2.0), cfg=c)
    assert len(traces) == 2


RING6 = graph.ring(6)
# Well-typed but invalid values (ill-typed ones, e.g. n_agents=6.0, are rejected first by the
# jaxtyping/beartype runtime check the test suite runs under).
BAD_CONFIG = [
    (dict(n_agents=2, edges=((0, 1),)), "n_agents"),
    (dict(dim=4, edges=RING6), "dim"),
    (dict(dt=0.0, edges=RING6), "dt"),
    (dict(duration=math.nan, edges=RING6), "duration"),
    (dict(duration=math.inf, edges=RING6), "duration"),
    (dict(duration=0.01, dt=0.01, edges=RING6), "duration"),
    (dict(edges=()), "graph.edges"),
    (dict(edges=((0, 6),)), "graph.edges"),
    (dict(edges=((1, 0),)), "graph.edges"),
    (dict(edges=((0, 1), (0, 1))), "graph.edges"),
    (dict(edges=RING6, mode="bogus"), "mode"),
    (dict(edges=RING6, trajectory="spiral"), "trajectory"),
    (dict(edges=RING6, record_every=-1), "record_every"),
    (dict(edges=RING6, sense_every=0), "sense_every"),
    (dict(edges=RING6, command_every=0), "command_every"),
    (dict(edges=RING6, latency_steps=-2), "latency_steps"),
]


@pytest.mark.parametrize("kwargs,field", BAD_CONFIG, ids=[f"{b[1]}-{i}" for i, b in enumerate(BAD_CONFIG)])
def test_invalid_config_raises(kwargs, field):
    with pytest.raises(ScenarioError) as info:
        Config(**kwargs)
    assert isinstance(info.value, ValueError)  # STYLE B5: Config validation raises ValueError
    assert info.value.field == field, str(info.value)


CFG6 = Config(n_agents=6, edges=graph.ring_with_chords(6))
BAD_OVERRIDES = [
    (dict(kapa_f=1.0), "kapa_f", "unknown parameter"),
    (dict(kappa_g=[1.0, 2.0, 3.0]), "kappa_g", "expected (6,)"),
    (dict(attack_bias=np.zeros((6, 3))), "attack_bias", "expected (6, 2)"),
    (dict(x0=np.zeros((5, 2))), "x0", "expected (6, 2)"),
    (dict(kappa_f="fast"), "kappa_f", "numeric"),
    (dict(kappa_f=-1.0), "kappa_f", ">= 0"),
    (dict(noise_gps=[1e-3, -1e-3]), "noise_gps", ">= 0"),
    (dict(chi=math.nan), "chi", "finite"),
    (dict(x0=np.full((6, 2), math.inf)), "x0", "finite"),
    (dict(edge_weights=-1.0), "edge_weights", ">= 0"),
    (dict(edge_weights=0.0), "edge_weights", "disconnected"),  # 0 = absent: no edge left
    (dict(sigma=-np.eye(2)), "sigma", "positive real part"),
    (dict(R_gps=np.diag([1e-6, 2e-6])), "R_gps", "isotropic_filter"),
    (dict(attack_on=np.full(6, 0.5)), "attack_on", "0 or 1"),
    (
        dict(attack_on=np.eye(6)[0], attack_t_start=np.full(6, 10.0), attack_t_end=np.full(6, 5.0)),
        "attack[agent 1].t_end",
        "> t_start",
    ),
    (dict(traj_times=[0.0, 0.0]), "traj_times", "increasing"),
    (dict(formation_times=[[5.0, 1.0]]), "formation_times", "t_reach"),
]


@pytest.mark.parametrize("overrides,field,phrase", BAD_OVERRIDES, ids=[b[1] for b in BAD_OVERRIDES])
def test_default_params_override_errors(overrides, field, phrase):
    with pytest.raises(ScenarioError) as info:
        default_params(CFG6, **overrides)
    _assert_clean(info.value)
    assert info.value.field == field, str(info.value)
    assert phrase in info.value.message, info.value.message


def test_default_params_overrides_broadcast_and_follow_dtype():
    p = default_params(CFG6, kappa_g=0.5, noise_gps=1e-3, dtype=jnp.float32)
    assert all(leaf.dtype == jnp.float32 for leaf in p)
    np.testing.assert_array_equal(np.asarray(p.kappa_g), np.full(6, 0.5, np.float32))
    assert float(p.kappa_g_max) == 0.5  # follows the overridden kappa_g
    np.testing.assert_array_equal(np.asarray(default_params(CFG6).xhat0), np.asarray(default_params(CFG6).x0))


def test_with_params_replaces_leaves_and_rejects_bad_names():
    sc = jaxtvfc.make_scenario()
    sc2 = jaxtvfc.with_params(sc, kappa_f=3.0, kappa_g=[1, 2, 3, 4, 5, 6])
    assert sc2.config is sc.config
    assert float(sc2.params.kappa_f) == 3.0 and sc2.params.kappa_f.dtype == sc.params.kappa_f.dtype
    np.testing.assert_array_equal(np.asarray(sc2.params.kappa_g), [1, 2, 3, 4, 5, 6])
    assert float(sc.params.kappa_f) == 2.0  # the original is untouched
    with pytest.raises(ScenarioError) as info:
        jaxtvfc.with_params(sc, kapa_f=1.0)
    assert info.value.field == "kapa_f"
    with pytest.raises(ScenarioError) as info:
        jaxtvfc.with_params(sc, kappa_g=[1.0, 2.0])
    assert info.value.field == "kappa_g"


_SWARM = """
[scenario]
n_agents = {n}
duration = 0.1
dt = 0.01

[graph]
kind = "{kind}"
{extra}

[formation]
keyframes = [{{ shape = "polygon", reach = 0.0 }}]
"""


def test_agent_limits_sparse_and_dense_graphs(tmp_path):
    """Sparse kinds go to MAX_AGENTS, the dense builders (all N^2 / 2 pairs) stop at MAX_DENSE_AGENTS;
    each refusal names the field, the limit and its reason (checked before any array is built)."""
    from jaxtvfc import limits

    with pytest.raises(limits.ResourceError, match=r"scenario.n_agents: must be at most 10,000 .*O\(N k\)"):
        jaxtvfc.load_scenario(_write(tmp_path, _SWARM.format(n=10_001, kind="ring", extra="")))
    for kind in limits.DENSE_GRAPH_KINDS:
        with pytest.raises(limits.ResourceError, match=rf"at most 1,000 with graph.kind = '{kind}'.*N\^2"):
            jaxtvfc.load_scenario(_write(tmp_path, _SWARM.format(n=1_001, kind=kind, extra="")))


def test_geometric_graph_kind(tmp_path):
    sc = jaxtvfc.load_scenario(_write(tmp_path, _SWARM.format(n=40, kind="geometric", extra="seed = 3")))
    assert sc.config.edges == graph.random_geometric(40, graph.geometric_radius(40), 3)
    sc = jaxtvfc.load_scenario(_write(tmp_path, _SWARM.format(n=40, kind="geometric", extra="radius = 0.5")))
    assert sc.config.edges == graph.random_geometric(40, 0.5, 0)
    with pytest.raises(ScenarioError, match=r"graph.radius: must be a number in \(0, 1.5\]"):
        jaxtvfc.load_scenario(_write(tmp_path, _SWARM.format(n=40, kind="geometric", extra="radius = 0")))
