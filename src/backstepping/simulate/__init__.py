"""Simulation of the plant (plant): open loop, state feedback, observer (obs) and compensator, all one DAE."""

from .feedback import GainFunction
from .loop import SimulationOptions, SimulationResult, simulate_open_loop, simulate_state_feedback
from .observer import (
    ObserverGains,
    observer_error_system,
    observer_injection,
    simulate_compensator,
    simulate_observer,
    zero_observer_gains,
)
from .system import DiscretePlant, Forcing, discretise

__all__ = [
    "SimulationOptions",
    "SimulationResult",
    "simulate_open_loop",
    "simulate_state_feedback",
    "simulate_observer",
    "simulate_compensator",
    "ObserverGains",
    "observer_injection",
    "observer_error_system",
    "zero_observer_gains",
    "GainFunction",
    "DiscretePlant",
    "Forcing",
    "discretise",
]
