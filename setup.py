"""Build hook for the optional compiled PSO kernel; everything else is in pyproject.toml.

``optional=True``: where no C compiler is available the install still succeeds and the planner
falls back to its pure-NumPy kernel (same results, about 10x slower per planning step).
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "flightd.planning._pso_c",
            sources=["flightd/planning/_pso_c.c"],
            extra_compile_args=["-O3"],  # -O3: the cost loops over particles vectorise
            optional=True,
        )
    ]
)
