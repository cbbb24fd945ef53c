"""The simulator side: SUMO's location and tools, the highway scenario and its config, the
libsumo simulation, SUMO-derived emission tables, and the bridge node that closes the loop.

May import ``nodes.net`` and the core; never ``roles``, ``launch`` or ``bench``.
"""
