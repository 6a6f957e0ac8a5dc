"""The wire: python-can bus factory and worst-case bus load of the DBC message set."""

from redpar_hil.wire.bus import (
    DEFAULT_BITRATE,
    BusOpenError,
    BusSettings,
    open_bus,
    resolve_bus_settings,
    socketcan_available,
)
from redpar_hil.wire.busload import BusLoadError, BusLoadReport, BusLoadRow, bus_load, frame_bits

__all__ = [
    "DEFAULT_BITRATE",
    "BusLoadError",
    "BusLoadReport",
    "BusLoadRow",
    "BusOpenError",
    "BusSettings",
    "bus_load",
    "frame_bits",
    "open_bus",
    "resolve_bus_settings",
    "socketcan_available",
]
