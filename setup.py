"""Package discovery (the rest of the build is declared in pyproject.toml).

jaxtvfc's own subpackages are found, never listed by hand; the two folders the wheel installs
under new names (``analysis/`` -> ``jaxtvfc.analysis``, ``sweeps/`` -> ``jaxtvfc.data``: their
``package-dir`` is in pyproject.toml) are the only names written here, since no finder can
discover a rename.
"""

from setuptools import find_packages, setup

setup(packages=find_packages(include=["jaxtvfc", "jaxtvfc.*"]) + ["jaxtvfc.analysis", "jaxtvfc.data"])
