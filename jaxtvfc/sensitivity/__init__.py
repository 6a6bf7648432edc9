"""Sensitivity: how a run's outcome moves with its numbers.

* :mod:`jaxtvfc.sensitivity.derivatives`: the differentiable objectives of one run (a named
  :class:`~jaxtvfc.sensitivity.derivatives.Objectives`) and their derivatives w.r.t. scenario keys
  (forward or reverse mode, checked by central differences).
* :mod:`jaxtvfc.sensitivity.local`: the scenario form: value, derivatives, elasticities and their
  intervals over noise draws at one scenario (``jaxtvfc sensitivity SCENARIO``).
* :mod:`jaxtvfc.sensitivity.sweep_form`: the sweep form: objective and derivatives at every row of
  a sweep, resumable, into a run directory like a sweep's.
* :mod:`jaxtvfc.sensitivity.attack_search`: the worst attack within a budget (optax, projected);
  :mod:`jaxtvfc.sensitivity.attack_report`: the search as ``jaxtvfc attack-search``'s report.
* :mod:`jaxtvfc.sensitivity.sobol`: global indices (SALib) over the batch kernel;
  :mod:`jaxtvfc.sensitivity.gsa`: ``jaxtvfc gsa`` (Morris or Sobol over a box of keys, written).
* :mod:`jaxtvfc.sensitivity.calibrate`: fitting free numbers to target metrics;
  :mod:`jaxtvfc.sensitivity.calibrate_study` (``[calibrate]`` studies) and
  :mod:`jaxtvfc.sensitivity.calibrate_report` (their reports).

The public names of :mod:`~jaxtvfc.sensitivity.derivatives` are re-exported here.
"""

from jaxtvfc.sensitivity import derivatives as derivatives
from jaxtvfc.sensitivity.derivatives import (
    OBJECTIVES as OBJECTIVES,
    SMOOTHNESS as SMOOTHNESS,
    KeyInput as KeyInput,
    ObjectiveAcc as ObjectiveAcc,
    Objectives as Objectives,
    apply_inputs as apply_inputs,
    attack_rows as attack_rows,
    check_objective as check_objective,
    check_wrt_key as check_wrt_key,
    choose_mode as choose_mode,
    derivative as derivative,
    differentiable_keys as differentiable_keys,
    fd_step as fd_step,
    init_acc as init_acc,
    objective as objective,
    objective_values as objective_values,
    profile_bias as profile_bias,
    resolve_keys as resolve_keys,
    run_objectives as run_objectives,
)

__all__ = [
    "OBJECTIVES", "SMOOTHNESS", "KeyInput", "ObjectiveAcc", "Objectives", "apply_inputs", "attack_rows",
    "check_objective", "check_wrt_key", "choose_mode", "derivative", "derivatives", "differentiable_keys",
    "fd_step", "init_acc", "objective", "objective_values", "profile_bias", "resolve_keys", "run_objectives",
]
