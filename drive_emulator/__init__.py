"""Three emulated CiA-402 servodrives on one CAN bus, with the coupled gimbal physics behind them.

Modules: ``emulator`` (the drives + plant + sensors on a python-can bus; lockstep ``poll`` or
real-time ``serve``), ``drive`` (one CANopen node and its power stage), ``cia402`` (the power
state machine), ``sdo`` / ``objects`` (SDO server, object store), ``cascade`` (the CSP PID
cascade, also used busless by ``gimbal-rt sim`` in mode "drive-pid"), ``sensors`` (the sensor
model, shared with the busless simulation) and ``cli`` (``drive-emulator``).

Layering: drive_emulator may use protocol and gimbal_rt.model; its command line
(drive_emulator/cli.py) may also import gimbal_rt.sim.scenario, the one reader of the scenario
format. In gimbal_rt, only gimbal_rt/sim/* (scenario, hardware, runner, summary) imports
drive_emulator.
"""
