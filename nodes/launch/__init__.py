"""What starts and drives fleets of node processes, and the one-shot commands: child processes
and the embedded router child, the static fleet, the closed-loop demo and its report, key
provisioning, the paper's experiments.

May import ``roles``, ``sumo``, ``net`` and the core; never ``bench``.
"""
