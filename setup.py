"""Build of fdi's compiled kernels (everything else is in pyproject.toml).

``fdi.core._kernels`` is optional: where no C compiler is found the package installs
without it and fdi.core runs the same operations in Python (the same bits, slower).
Floating-point contraction is off so that the kernels round as their Python references.
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "fdi.core._kernels",
            sources=["fdi/core/_kernels.c"],
            extra_compile_args=["-O2", "-ffp-contract=off", "-fno-fast-math"],
            optional=True,
        )
    ]
)
