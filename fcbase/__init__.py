"""What every layer may use: the error hierarchy, YAML with source lines, physical units.

The bottom of the layering (docs/architecture.md): it imports nothing of ours, so
``protocol``, ``gcs`` and ``vehicle_sim`` can all build on it.

* :mod:`fcbase.errors`: :class:`FormationError` and its subclasses;
* :mod:`fcbase.yamlsource`: YAML text -> plain values, with the line of every key path;
* :mod:`fcbase.units`: quantities such as ``"5 g"`` or ``"97 kn"`` converted to SI;
* :mod:`fcbase.numba_cache`: numba's on-disk cache locked for processes compiling at once.
"""
