"""What the simulator of a task accepts, for packages that may reach the simulator only through the collector."""
from __future__ import annotations

import dataclasses

from ..errors import UserError


def sim_parameters(spec) -> dict:
    """The task's simulator configuration fields and their defaults (what `sim_params` may set)."""
    try:
        import sim
    except ImportError:
        raise UserError("the simulator package `sim` is not importable (reinstall: pip install -e .)") from None
    try:
        env = sim.make(spec.sim or spec.name, sensors={"enabled": ()})   # renders nothing, builds no physics
    except (TypeError, ValueError) as e:
        raise UserError(f"simulator: {e}") from None
    return {f.name: getattr(env.cfg, f.name) for f in dataclasses.fields(env.cfg)}
