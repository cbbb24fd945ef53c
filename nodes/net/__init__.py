"""The wire and the plumbing every node program shares.

Zenoh sessions and config (``runtime``, ``zconfig``, ``topics``, ``router``), process lifecycle
(readiness line, signals, exit codes), key files, signed reports, the zone's TOML config and
console/JSON output. May import only the pure core (``mpccsas``) and libraries; never another
``nodes`` subpackage.
"""
