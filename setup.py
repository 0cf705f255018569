"""Build of fdi's compiled extensions (everything else is in pyproject.toml).

``fdi.core._kernels`` (the core's kernels for small arrays) and ``fdi.wire._fast`` (the
decoder's fast path for valid payloads) are optional: where no C compiler is found the
package installs without them and the same operations run in Python (the same bits,
slower). Floating-point contraction is off so that the kernels round as their Python
references.
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "fdi.core._kernels",
            sources=["fdi/core/_kernels.c"],
            extra_compile_args=["-O2", "-ffp-contract=off", "-fno-fast-math"],
            optional=True,
        ),
        Extension(
            "fdi.wire._fast",
            sources=["fdi/wire/_fast.c"],
            extra_compile_args=["-O2", "-fno-fast-math"],
            optional=True,
        ),
    ]
)
