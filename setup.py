"""Build of the compiled kernels; the rest of the metadata is in pyproject.toml.

The kernels (``qpsolvers_partition/*.pyx``) are optional: where they cannot
be compiled the package installs anyway and runs the same loops in numpy
(several times slower at muscle sizes, see docs/results.md) and the sparse
factorisations in SuperLU.
"""

from Cython.Build import cythonize
from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext


class BuildExt(build_ext):
    """The interior point step's loops round as numpy does, operation by operation.

    No fused multiply-adds: GCC and Clang are told so; MSVC does not fuse
    by default (its /fp:precise) and does not know the flag.
    """

    def build_extension(self, ext):
        if ext.name.endswith("_interior_steps") and self.compiler.compiler_type != "msvc":
            ext.extra_compile_args = [*ext.extra_compile_args, "-ffp-contract=off"]
        super().build_extension(ext)


setup(
    cmdclass={"build_ext": BuildExt},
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
                optional=True,
            ),
        ],
        language_level=3,
    )
)
