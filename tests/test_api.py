"""Pins the public names of ``jaxtvfc`` (STYLE A2): changing them must be a deliberate act.

If a test here fails because the API changed on purpose, update the expected names below in the
same change (and the README / docs that use them).
"""

from __future__ import annotations

import enum
import importlib
import inspect
import types

import jax
import pytest

import jaxtvfc

MODULES = {
    "attacks",
    "config",
    "controller",
    "defaults",
    "detector",
    "dynamics",
    "errors",
    "estimator",
    "extend",
    "graph",
    "kinds",
    "metrics",
    "noise",
    "scenario",
    "sensors",
    "stability",
    "tables",
    "trajectories",
}
FUNCTIONS = {
    "enable_x64",
    "init_sim",
    "load_scenario",
    "make_scenario",
    "sim_step",
    "simulate",
    "simulate_one",
    "with_params",
}
CLASSES = {
    "Config",
    "JaxtvfcError",
    "Mode",
    "Params",
    "Scenario",
    "ScenarioError",
    "SimResult",
    "SimState",
    "StepOut",
}
# The documented public surface of each module whose ``__all__`` this change introduced or
# reshaped (internals carry a leading underscore).
MODULE_ALL = {
    "engine": {
        "Chunks",
        "ENGINES",
        "ENGINE_ENV",
        "NOISE_MODES",
        "CommonNoise",
        "Engine",
        "EngineError",
        "HashNoise",
        "IndependentNoise",
        "NoiseMode",
        "Record",
        "SHARD_MIN_BATCH",
        "SOA_MAX_ELEMENT_OPS",
        "SOA_MIN_WORK",
        "UnsupportedPrimitiveError",
        "as_noise",
        "batch_size",
        "broadcast_params",
        "cache_size",
        "choose_engine",
        "run",
        "run_batch",
        "seed_keys",
        "stack_params",
        "step_element_ops",
        "swarm_lanes",
        "take",
        "unpaired_rbar",
    },
    "detector": {
        "DetectorOut",
        "DetectorState",
        "StealthForms",
        "decide",
        "detector_step",
        "gps_quality",
        "idle_output",
        "init_detector",
        "kl_gaussian",
        "nis_statistic",
        "resilient_update",
        "stealth_budget",
    },
    "noise": {
        "ATTACK_CHANNELS",
        "CHANNELS",
        "NoiseSample",
        "draw_noise",
        "draw_key",
        "master_key",
        "noise_from_flat",
        "noise_size",
        "standard_normal",
        "zero_noise",
    },
    "sensors": {"Readings", "SensorState", "init_sensors", "relative_noise", "sensors_step"},
    "stability": {"Exponents", "SWEEP_COLUMNS", "boundary", "closed_loop_gain", "continuous_exponent", "exponents",
                  "sampled_exponent", "scenario_exponents", "sweep_columns", "unsupported"},
    "tables": {"SUMMARY_PER_AGENT", "SUMMARY_SCALARS", "mean_interval", "resmetric_figure", "summary_frame",
               "t_half_width", "timeseries_frame"},
    "estimator": {"EIFState", "covariance", "eif_predict", "eif_update_gps", "eif_update_relative", "init_eif"},
}


def test_public_names_exist():
    missing = {n for n in MODULES | FUNCTIONS | CLASSES | {"__version__"} if not hasattr(jaxtvfc, n)}
    assert not missing, f"missing from jaxtvfc: {sorted(missing)}"


def test_package_all_is_the_pinned_surface():
    assert set(jaxtvfc.__all__) == MODULES | FUNCTIONS | CLASSES | {"__version__"}


def test_modules_are_modules_of_the_package():
    for name in MODULES:
        mod = getattr(jaxtvfc, name)
        assert isinstance(mod, types.ModuleType), name
        assert mod.__name__ == f"jaxtvfc.{name}"


def test_module_public_surfaces():
    for name, expected in MODULE_ALL.items():
        mod = importlib.import_module(f"jaxtvfc.{name}")
        assert set(mod.__all__) == expected, name
        for attr in expected:
            assert hasattr(mod, attr), f"{name}.{attr}"


def test_public_modules_declare_all():
    """Every concept module states its surface; a declared name must exist."""
    declared = set(MODULE_ALL) | {"defaults", "dynamics", "errors", "graph", "metrics", "trajectories"}
    for name in MODULES:
        mod = getattr(jaxtvfc, name)
        assert name not in declared or hasattr(mod, "__all__"), name
        missing = [a for a in getattr(mod, "__all__", ()) if not hasattr(mod, a)]
        assert not missing, f"{name}.__all__ names missing attributes: {missing}"


def test_reexports_are_the_module_objects():
    assert jaxtvfc.Config is jaxtvfc.config.Config
    assert jaxtvfc.Params is jaxtvfc.config.Params
    assert jaxtvfc.Mode is jaxtvfc.config.Mode
    assert jaxtvfc.Scenario is jaxtvfc.scenario.Scenario
    assert jaxtvfc.load_scenario is jaxtvfc.scenario.load_scenario
    assert jaxtvfc.make_scenario is jaxtvfc.scenario.make_scenario
    assert jaxtvfc.with_params is jaxtvfc.scenario.with_params
    assert jaxtvfc.ScenarioError is jaxtvfc.errors.ScenarioError
    assert jaxtvfc.JaxtvfcError is jaxtvfc.errors.JaxtvfcError
    from jaxtvfc import _simulate

    for name in ("simulate", "simulate_one", "init_sim", "sim_step", "SimResult", "SimState", "StepOut"):
        assert getattr(jaxtvfc, name) is getattr(_simulate, name), name


def test_simulate_is_the_function_even_after_importing_every_submodule():
    """No module is called ``jaxtvfc.simulate`` (the closed loop is the private ``_simulate``), so
    importing every submodule cannot shadow the ``simulate`` function."""
    import pkgutil

    for info in pkgutil.iter_modules(jaxtvfc.__path__):
        if info.name != "__main__":
            importlib.import_module(f"jaxtvfc.{info.name}")
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module("jaxtvfc.simulate")
    assert callable(jaxtvfc.simulate) and not isinstance(jaxtvfc.simulate, types.ModuleType)
    assert jaxtvfc.simulate.__module__ == "jaxtvfc._simulate"


def test_signatures():
    def params(f):
        return list(inspect.signature(f).parameters)

    assert params(jaxtvfc.load_scenario) == ["path"]
    assert params(jaxtvfc.make_scenario) == ["sections"]
    assert params(jaxtvfc.with_params) == ["scenario", "overrides"]
    sig = inspect.signature(jaxtvfc.simulate)
    assert list(sig.parameters)[:2] == ["scenario", "key"]
    for kw in ("seed", "params", "record_every", "metric_groups"):
        assert sig.parameters[kw].kind is inspect.Parameter.KEYWORD_ONLY, kw
    assert params(jaxtvfc.enable_x64) == ["enable"]
    from jaxtvfc import engine

    sig = inspect.signature(engine.run)
    assert list(sig.parameters)[:3] == ["cfg", "params", "key"]
    for kw in ("vary", "batch", "noise", "engine", "chunks", "record", "metric_groups"):
        assert sig.parameters[kw].kind is inspect.Parameter.KEYWORD_ONLY, kw
    assert len(sig.parameters) == 10


def test_container_kinds():
    assert jaxtvfc.Scenario._fields == ("config", "params", "name", "seed", "description")
    assert issubclass(jaxtvfc.Scenario, tuple)  # a NamedTuple
    assert issubclass(jaxtvfc.Params, tuple) and hasattr(jaxtvfc.Params, "_fields")
    for field in (
        "kappa_f",
        "kappa_g",
        "sigma",
        "edge_weights",
        "attack_scale",
        "attack_bias",
        "attack_rate",
        "attack_ca",
        "Q",
        "R_gps",
        "R_rel",
        "chi",
        "x0",
    ):
        assert field in jaxtvfc.Params._fields, field
    import dataclasses

    assert dataclasses.is_dataclass(jaxtvfc.Config)
    assert jaxtvfc.Config.__dataclass_params__.frozen
    assert issubclass(jaxtvfc.Mode, enum.Enum)
    assert {m.value for m in jaxtvfc.Mode} == {"none", "cl", "gain", "cl_gain"}


def test_error_hierarchy():
    assert issubclass(jaxtvfc.ScenarioError, jaxtvfc.JaxtvfcError)
    assert issubclass(jaxtvfc.ScenarioError, ValueError)
    assert issubclass(jaxtvfc.errors.GraphError, jaxtvfc.ScenarioError)
    err = jaxtvfc.ScenarioError("gains.kappa_f", "must be >= 0")
    assert (err.field, err.message, str(err)) == (
        "gains.kappa_f",
        "must be >= 0",
        "gains.kappa_f: must be >= 0",
    )


def test_enable_x64_toggles_jax_precision():
    assert jax.config.read("jax_enable_x64")  # conftest
    try:
        jaxtvfc.enable_x64(False)
        assert not jax.config.read("jax_enable_x64")
        assert jaxtvfc.config.default_float_dtype() == jax.numpy.float32
    finally:
        jaxtvfc.enable_x64()
    assert jax.config.read("jax_enable_x64")
    assert jaxtvfc.config.default_float_dtype() == jax.numpy.float64
