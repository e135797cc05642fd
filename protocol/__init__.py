"""What both ends of the bus share, and nothing else: the drive's object dictionary
(``gimbal_drive.eds`` read by ``eds``), CiA 301 / CiA 402 constants and words (``cia301``,
``cia402``), data types, PDO layouts and codecs (``pdo``), unit scaling (``scaling``), bus-load
arithmetic (``busload``) and opening a python-can bus from config (``bus``). Imports neither
``gimbal_rt`` nor ``drive_emulator``.
"""
