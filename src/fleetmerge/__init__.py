"""fleetmerge: learn one robot policy from a fleet by merging weights instead of pooling data.

The package root stays light: heavy or optional dependencies (simulators, Flower) are imported
only by the modules that need them.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
