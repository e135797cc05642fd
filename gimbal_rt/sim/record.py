"""The per-cycle record of a simulation: re-exported from :mod:`gimbal_rt.cycle.record`, which
owns the layout now that sim, run and replay share one cycle. Must not write files."""

from __future__ import annotations

from gimbal_rt.cycle.record import COLUMNS, FIELDS, NCOL, CycleRecord, column_index, field_slice

__all__ = ["COLUMNS", "FIELDS", "NCOL", "CycleRecord", "column_index", "field_slice"]
