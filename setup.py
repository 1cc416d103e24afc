"""The one compiled piece: learn._discrete_point, the discrete field's one-point velocity (learn/discrete_point.c).

Optional: where it cannot be built (no C compiler) the package installs without it and the same query runs in
numpy (``learn.discrete.COMPILED_QUERY`` is False, ``serve start`` says so); everything else is in pyproject.toml.
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension("learn._discrete_point", ["learn/discrete_point.c"], optional=True)])
