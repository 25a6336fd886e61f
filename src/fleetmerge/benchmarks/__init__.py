"""Fleet benchmarks: what each robot holds, the policy it trains, how the fleet is scored.

Each suite implements :class:`fleetmerge.fleet.benchmark.Benchmark`;
:func:`fleetmerge.benchmarks.registry.make_benchmark` builds one by name, and
:mod:`fleetmerge.benchmarks.presets` holds every suite's named budgets. Importing this package
imports nothing heavy (the command line reads the presets for its help).
"""
