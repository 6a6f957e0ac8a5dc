"""User interface of the rig: the monitor model (frames -> state) and the terminal dashboard."""

from __future__ import annotations

from .dashboard import DashboardProcess, render, run_monitor
from .monitor import DriveSnapshot, MonitorModel, MonitorSnapshot

__all__ = ["DashboardProcess", "DriveSnapshot", "MonitorModel", "MonitorSnapshot", "render", "run_monitor"]
