"""``mpccsas bench``: the benchmarks (fan-out floor, protocol skeleton, live rounds, MPyC,
in-process micro-benchmarks) and the report that sets them side by side.

The top layer below the CLI: may import every other ``nodes`` subpackage and the core.
"""
