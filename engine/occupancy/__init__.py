"""Occupancy: the log-odds grid the robot builds, and map_server files (Nav2's format)."""

from engine.occupancy.grid import GridConfig, LogOddsGrid
from engine.occupancy.mapio import FREE, OCCUPIED, UNKNOWN, MapMode, OccupancyMap

__all__ = ["FREE", "OCCUPIED", "UNKNOWN", "GridConfig", "LogOddsGrid", "MapMode", "OccupancyMap"]
