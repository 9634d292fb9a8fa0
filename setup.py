"""Build of the optional compiled hot paths (munin_cli/fast/_kernels.c, docs/simulator.md
"Compiled path"). Everything else is in pyproject.toml.

The extension is optional: without a C compiler the install still succeeds and munin runs on
the plain-Python reference (same numbers, slower). The flags keep the compiled arithmetic
identical to CPython's: no floating-point contraction into FMA, no fast-math."""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "munin_cli.fast._kernels",
            ["munin_cli/fast/_kernels.c"],
            extra_compile_args=["-O2", "-ffp-contract=off", "-fno-fast-math", "-std=c11"],
            optional=True,
        )
    ]
)
