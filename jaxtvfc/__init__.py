"""jaxtvfc: JAX-vectorized Monte Carlo resilience analyzer for time-varying formation tracking
under GPS deception attacks (Liu, Liu, Song, "Resilient Time-Varying Formation Tracking for
Mobile Robot Networks under Deception Attacks on Positioning").

Public API: the closed loop (``simulate``, ``simulate_one``, ``init_sim``, ``sim_step`` and their
containers, from the private ``jaxtvfc._simulate``), the scenario entry points, and one module
per concept as a namespace: ``attacks``, ``config``, ``controller``, ``defaults``,
``detector``, ``dynamics``, ``errors``, ``estimator``, ``graph``, ``metrics``, ``noise``,
``scenario``, ``sensors``, ``stability`` (the exact stability reference, NumPy/SciPy), ``tables`` (pandas), ``trajectories``.

Library code never touches ``jax.config``; call :func:`enable_x64` (the CLI and the tests do)
*before* creating arrays to get the default float64 precision.
"""

from jaxtvfc import (
    attacks as attacks,
    config as config,
    controller as controller,
    defaults as defaults,
    detector as detector,
    dynamics as dynamics,
    errors as errors,
    estimator as estimator,
    extend as extend,
    graph as graph,
    kinds as kinds,
    metrics as metrics,
    noise as noise,
    scenario as scenario,
    sensors as sensors,
    stability as stability,
    tables as tables,
    trajectories as trajectories,
)
from jaxtvfc._simulate import (
    SimResult as SimResult,
    SimState as SimState,
    StepOut as StepOut,
    init_sim as init_sim,
    sim_step as sim_step,
    simulate as simulate,
    simulate_one as simulate_one,
)
from jaxtvfc.config import Config as Config, Mode as Mode, Params as Params
from jaxtvfc.errors import JaxtvfcError as JaxtvfcError, ScenarioError as ScenarioError
from jaxtvfc.scenario import (
    Scenario as Scenario,
    load_scenario as load_scenario,
    make_scenario as make_scenario,
    with_params as with_params,
)

__version__ = "0.1.0"

__all__ = [
    # concept modules
    "attacks", "config", "controller", "defaults", "detector", "dynamics", "errors", "estimator",
    "extend", "graph", "kinds", "metrics", "noise", "scenario", "sensors", "stability", "tables", "trajectories",
    # the closed loop
    "SimResult", "SimState", "StepOut", "init_sim", "sim_step", "simulate", "simulate_one",
    # scenarios and containers
    "Config", "Mode", "Params", "Scenario", "load_scenario", "make_scenario", "with_params",
    "JaxtvfcError", "ScenarioError", "enable_x64", "__version__",
]


def __getattr__(name: str):
    # ``jaxtvfc.engine`` (and the other layers above the model) on first use, so that importing the
    # model never imports the layers that use it (STYLE A3).
    if name in ("engine", "sweep", "sensitivity", "cli", "io", "resources"):
        import importlib

        return importlib.import_module(f"jaxtvfc.{name}")
    raise AttributeError(f"module 'jaxtvfc' has no attribute {name!r}")


def enable_x64(enable: bool = True) -> None:
    """Turn JAX's float64 mode on (entry points call this before importing data)."""
    import jax

    jax.config.update("jax_enable_x64", enable)
