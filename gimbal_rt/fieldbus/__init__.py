"""The fieldbus master: CiA-402 drives over CAN, as the service sees them (see ``master.py``)."""

from gimbal_rt.fieldbus.master import Cia402Master, DriveFault, MasterConfig, MasterError

__all__ = ["Cia402Master", "DriveFault", "MasterConfig", "MasterError"]
