"""Simulator of the opti-acoustic tank with turbidity and exact ground truth.

``SimConfig`` (pydantic, the spec's defaults) -> :func:`simulate` ->
:class:`~sonar_mast3r.io.Dataset` (optionally written as a native dataset);
:func:`simulate_turbidity_sweep` shades one geometry pass at several turbidities.
See ``docs/simulator.md``.
"""

from sonar_mast3r.sim.config import PRESET_NTU, SimConfig, load_config, preset_ntu
from sonar_mast3r.sim.simulate import Simulator, simulate, simulate_turbidity_sweep

__all__ = [
    "PRESET_NTU",
    "SimConfig",
    "Simulator",
    "load_config",
    "preset_ntu",
    "simulate",
    "simulate_turbidity_sweep",
]
