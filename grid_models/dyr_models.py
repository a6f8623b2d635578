"""Every PSS/E DYR model dsebench reads, by name: the machines' declarations
(:mod:`dsebench.grid_models.model_specs`), each exciter's and governor's (with its class in
:mod:`dsebench.grid_models.controllers`) and the stabiliser IEEEST (read, not simulated)."""

from __future__ import annotations

from .controllers import SPECS as CONTROLLER_SPECS
from .model_specs import IEEEST, MACHINES, ModelSpec

MODELS: dict[str, ModelSpec] = {m.name: m for m in (*MACHINES, *CONTROLLER_SPECS, IEEEST)}
MODEL_GROUP: dict[str, str] = {m.name: m.group for m in MODELS.values()}
