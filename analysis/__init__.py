"""Host-side analysis: plots, paper reproduction, benchmarks (reads results, never traced).

This folder sits at the repository's top level and is installed as the subpackage
``jaxtvfc.analysis`` (``[tool.setuptools] package-dir``): import it as ``jaxtvfc.analysis``, never
as a top-level ``analysis``.
"""
