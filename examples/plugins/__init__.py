"""Example plug-ins written only against the public API (:mod:`jaxtvfc.extend`, ``docs/extending.md``).

* :mod:`examples.plugins.sprt`: Wald's sequential probability ratio test on the GPS innovation
  (a detector the library lacks);
* :mod:`examples.plugins.oscillating`: a slowly oscillating GPS spoof (an attack it lacks).

Load them with ``plugins = ["examples.plugins.sprt", "examples.plugins.oscillating"]`` in a
scenario or spec (run from the repository root, or put it on ``PYTHONPATH``).
"""
