"""The programs round the pure core: zenoh nodes, the SUMO bridge, launchers, benchmarks, the CLI.

Subpackages by concern, in dependency order (a module imports only from packages listed before
its own, and from its own): ``net`` (the wire and node plumbing), ``sumo`` (the simulator side),
``roles`` (one shell per protocol node kind), ``launch`` (fleet, demo, processes, commands),
``bench`` (the benchmarks); ``cli`` on top. Module list: nodes/README.md.
"""
