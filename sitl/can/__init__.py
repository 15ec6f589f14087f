"""The SITL's CAN side: an slcan (Lawicel ASCII) adapter on a pty with DroneCAN ESC and servo
nodes behind it (``ihmpc-sitl --can-link PATH``; docs/can.md).

``slcan``      sans-I/O Lawicel protocol of the adapter (host commands in, frames and replies out)
``transfers``  DroneCAN message objects ↔ frames on the ``dronecan`` package (pydronecan), no bus
``nodes``      emulated ESC nodes (one per motor) and a servo node (with servos): command
               timeouts, status messages; and
               :class:`~sitl.can.nodes.CanBusEmulator`, what :class:`sitl.sim.Simulation` drives

The SITL never imports the daemon: the DroneCAN on the wire is pydronecan's, the daemon's is its
own codec (:mod:`daemon.can.codec`, :mod:`daemon.can.dsdl`), so a flight over the slcan pty
checks one against the other.
"""
