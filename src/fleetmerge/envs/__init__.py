"""Benchmarks: environments, experts and scores, one module per benchmark.

``actor`` holds the ``Actor`` protocol every benchmark evaluates policies through; ``linear`` is
the partially observed linear-control benchmark with its LQG expert; ``digits`` is the supervised
8-step row-sequence benchmark. Import the submodule you need: this package imports nothing, so
optional simulator dependencies stay out of ``import fleetmerge.envs``.
"""

__all__: list[str] = []
