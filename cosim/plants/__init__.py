"""Plants the master steps: the `Plant` protocol, `FMUPlant`, which runs any FMI 2.0/3.0 FMU, and
`IsolatedPlant`, the same in a worker process so that a native crash of the FMU cannot end the caller."""
from cosim.plants.base import Plant
from cosim.plants.fmu import FMUPlant
from cosim.plants.isolated import IsolatedPlant

__all__ = ["FMUPlant", "IsolatedPlant", "Plant"]
