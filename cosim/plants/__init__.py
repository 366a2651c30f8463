"""Plants the master steps: the `Plant` protocol and `FMUPlant`, which runs any FMI 2.0/3.0 FMU."""
from cosim.plants.base import Plant
from cosim.plants.fmu import FMUPlant

__all__ = ["FMUPlant", "Plant"]
