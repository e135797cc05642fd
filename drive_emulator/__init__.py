"""Three emulated CiA-402 servodrives on one CAN bus, with the coupled gimbal physics behind them.

Modules: ``emulator`` (the drives + plant + sensors on a python-can bus; lockstep ``poll`` or
real-time ``serve``), ``drive`` (one CANopen node and its power stage), ``cia402`` (the power
state machine), ``sdo`` / ``objects`` (SDO server, object store), ``cascade`` (the CSP PID
cascade, also used busless by ``gimbal-rt sim`` in mode "drive-pid"), ``sensors`` (the sensor
model, shared with the busless simulation), ``scenario`` and ``cli`` (``drive-emulator``).
Uses ``protocol`` and ``gimbal_rt.model`` only.
"""
