"""The one compiled part: the plane rows of a controller tick (agentd/control/_planes.c).

Everything else is declared in pyproject.toml. The extension is optional: without a C
compiler (or Python's headers) the install goes on, and the controller uses the numpy
code it was written from (agentd.control.mpc, ``_fill_plane_rows``), which gives the
same rows bitwise. ``-ffp-contract=off``: no fused multiply-add, so that each operation
rounds as numpy's does."""

from setuptools import Extension, setup

setup(ext_modules=[Extension("agentd.control._planes", ["agentd/control/_planes.c"], optional=True,
                             extra_compile_args=["-O2", "-ffp-contract=off", "-fno-fast-math"])])
