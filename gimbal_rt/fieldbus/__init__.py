"""The fieldbus master: CiA-402 drives over CAN, as the service sees them.

``master.py`` is the coordinator (:class:`Cia402Master`); its CANopen services live one module
each beside it (docs/fieldbus.md "The master's parts"): link, sdo, nmt, pdo, cia402, heartbeat,
sync, latch. ``hardware.py`` adapts the master to the cycle's Hardware protocol.
"""

from gimbal_rt.fieldbus.master import Cia402Master, DriveFault, MasterConfig, MasterError

__all__ = ["Cia402Master", "DriveFault", "MasterConfig", "MasterError"]
