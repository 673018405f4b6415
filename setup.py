"""Build hook for the optional compiled kernels; everything else is in pyproject.toml.

``optional=True``: where no C compiler is available the install still succeeds; the planner
falls back to its pure-NumPy PSO kernel and its Python step, the control step to its pure Python
law, the control tick's mocap polls to their pure Python, the gate's setpoint check and the timing
rings to their pure Python, the peer states' decoder to its regular expression, the state encoder
and the flight log's message packing to their Python and the lockstep simulator to its Python
inner step (same results, slower).
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "flightd.planning._pso_c",
            sources=["flightd/planning/_pso_c.c"],
            # -O3 vectorises the cost loops over the particles; -fno-math-errno lets sqrt stay an
            # instruction there (the same IEEE result; errno is never read); the Python reference's
            # arithmetic to the bit: no contraction of a * b + c into one fma
            extra_compile_args=["-O3", "-fno-math-errno", "-ffp-contract=off"],
            optional=True,
        ),
        Extension(
            "flightd.control._law_c",
            sources=["flightd/control/_law_c.c"],
            # the pure step's arithmetic to the bit: no contraction of a * b + c into one fma
            extra_compile_args=["-O3", "-fno-math-errno", "-ffp-contract=off"],
            optional=True,
        ),
        Extension(
            "flightd.io._peer_state_c",
            sources=["flightd/io/_peer_state_c.c"],
            # q's norm summed as wire._norm4 sums it: no contraction of a * b + c into one fma
            extra_compile_args=["-O2", "-fno-math-errno", "-ffp-contract=off"],
            optional=True,
        ),
        Extension(
            "flightd.io._state_c",
            sources=["flightd/io/_state_c.c"],
            # the overflow checks' sums as Python adds them: no reassociation
            extra_compile_args=["-O2", "-fno-math-errno", "-ffp-contract=off"],
            optional=True,
        ),
        Extension(
            "flightd.io._mocap_c",
            sources=["flightd/io/_mocap_c.c"],
            # the pure poll's arithmetic to the bit, as for the law
            extra_compile_args=["-O3", "-fno-math-errno", "-ffp-contract=off"],
            optional=True,
        ),
        Extension(
            "flightd.io._flightlog_c",
            sources=["flightd/io/_flightlog_c.c"],
            # no arithmetic: floats are formatted by the interpreter's own repr
            extra_compile_args=["-O2"],
            optional=True,
        ),
        Extension(
            "flightd.vehicle._step_c",
            sources=["flightd/vehicle/_step_c.c"],
            # the pure tilt's arithmetic to the bit, as for the law
            extra_compile_args=["-O2", "-fno-math-errno", "-ffp-contract=off"],
            optional=True,
        ),
        Extension(
            "sim._inner_c",
            sources=["sim/_inner_c.c"],
            extra_compile_args=["-O3", "-fno-math-errno"],
            optional=True,
        ),
    ]
)
