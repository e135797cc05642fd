"""MCAP logging of the cycle, and what reads the logs: recover, export, replay, report.

``channels`` (what each channel holds), ``ring`` + ``sink`` (the cycle's hand-over), ``writer``
(encoding and files, off the cycle's thread), ``reader`` (a log back as arrays and events),
``recover``, ``export``, ``replay``, ``report``, ``live`` (Foxglove WebSocket), ``cli``.
"""
