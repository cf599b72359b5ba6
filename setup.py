"""Build of the compiled kernels; the rest of the metadata is in pyproject.toml.

The kernels (``qpsolvers_partition/*.pyx``) are optional: where they cannot
be compiled the package installs anyway and runs the same loops in numpy
(several times slower at muscle sizes, see docs/results.md) and the sparse
factorisations in SuperLU.
"""

import sys

from Cython.Build import cythonize
from setuptools import Extension, setup

# The interior point step's loops must round as numpy does, operation by
# operation: no fused multiply-adds (MSVC does not fuse by default).
NO_CONTRACTION = [] if sys.platform == "win32" else ["-ffp-contract=off"]

setup(
    ext_modules=cythonize(
        [
            Extension(
                "qpsolvers_partition._lean", ["qpsolvers_partition/_lean.pyx"], optional=True
            ),
            Extension(
                "qpsolvers_partition._dual_kernel",
                ["qpsolvers_partition/_dual_kernel.pyx"],
                optional=True,
            ),
            Extension(
                "qpsolvers_partition._sparse_ldl",
                ["qpsolvers_partition/_sparse_ldl.pyx"],
                optional=True,
            ),
            Extension(
                "qpsolvers_partition._ordering",
                ["qpsolvers_partition/_ordering.pyx"],
                optional=True,
            ),
            Extension(
                "qpsolvers_partition._equilibration",
                ["qpsolvers_partition/_equilibration.pyx"],
                optional=True,
            ),
            Extension(
                "qpsolvers_partition._interior_steps",
                ["qpsolvers_partition/_interior_steps.pyx"],
                extra_compile_args=NO_CONTRACTION,
                optional=True,
            ),
        ],
        language_level=3,
    )
)
