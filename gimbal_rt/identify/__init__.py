"""Commissioning: identification of the gimbal's parameters (``gimbal-rt identify``).

The excitation and its safety limits (:mod:`gimbal_rt.identify.excitation`), the fit
(:mod:`gimbal_rt.identify.fit`), the report page (:mod:`gimbal_rt.identify.report`) and
the command line (:mod:`gimbal_rt.identify.cli`).
Layering: may import model, sim (the embedded drives), log, cycle and fieldbus; nothing but
the command line imports it.
"""
