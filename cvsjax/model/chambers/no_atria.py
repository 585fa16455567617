"""No atria (option `atria = "none"`): the veins feed the ventricles directly, as in the
paper's loop (docs/model.md section 2)."""

from __future__ import annotations

from ._group import ChamberGroup


class NoAtria(ChamberGroup):
    """The paper's loop: the pulmonary veins feed the mitral valve, the vena cava the
    tricuspid; the ventricular driver is the literal one of section 3."""

    name = "none"
    description = "no atria (the veins feed the ventricles)"
    choose = "atria = 'none' (--set atria=none)"
    native_code = 0


__all__ = ["NoAtria"]
