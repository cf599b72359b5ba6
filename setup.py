"""Build of the compiled kernels; the rest of the metadata is in pyproject.toml.

The kernels (``qpsolvers_partition/*.pyx``) are optional: where they cannot
be compiled the package installs anyway and runs the same loops in numpy
(several times slower at muscle sizes, see docs/results.md) and the sparse
factorisations in SuperLU.
"""

from Cython.Build import cythonize
from setuptools import Extension, setup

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
        ],
        language_level=3,
    )
)
