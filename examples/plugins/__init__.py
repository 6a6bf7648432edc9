"""Example plug-ins written only against the public API (:mod:`jaxtvfc.extend`, ``docs/extending.md``).

* :mod:`examples.plugins.sprt`: Wald's sequential probability ratio test on the GPS innovation
  (a detector the library lacks);
* :mod:`examples.plugins.oscillating`: a slowly oscillating GPS spoof (an attack it lacks).

Load them with ``plugins = ["sprt.py", "oscillating.py"]`` in a scenario or spec (paths relative
to that file, as in ``sweep.toml`` here), or by module name (``"examples.plugins.sprt"``) with the
repository on ``PYTHONPATH``.
"""
