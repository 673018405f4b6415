"""``flightd sim``: missions of the simulator and the daemons as processes, and their evaluation.

:mod:`sim.scenario.runner` (the command, reached from ``flightd`` through its ``flightd.commands``
entry point), :mod:`sim.scenario.stack` (the process stack the runner, the tests and the
benchmarks start), :mod:`sim.scenario.scenario` (scenario files), :mod:`sim.scenario.metrics`
and :mod:`sim.scenario.plots` (matplotlib). Runs on the caller's thread; importing this package
imports nothing.
"""
