"""One thin shell per protocol node kind round the core's state machine: base station, vehicle,
dummy, and the observer that launchers use to watch a zone; plus the cost-model resolver.

May import ``nodes.sumo`` (a vehicle's cost model can be a table sampled from a SUMO emission
class), ``nodes.net`` and the core; never ``launch`` or ``bench``.
"""
