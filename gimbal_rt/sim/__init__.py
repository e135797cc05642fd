"""Simulation: scenario files, the busless closed loop, its record and summary, the `sim` command.

The one place in gimbal_rt that may import drive_emulator (it wires plant, sensors and
controller together): ``scenario``, ``hardware``, ``runner`` and ``summary`` do; and
drive_emulator's command line imports ``scenario``, the one reader of the scenario format.
``scenario`` parses and validates; ``runner`` runs; ``summary`` and ``record`` hold the
results; ``cli`` is ``gimbal-rt sim``.
"""
