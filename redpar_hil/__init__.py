"""redpar-hil: hardware-in-the-loop simulator for the firmware of a redundant planar parallel robot."""

__version__ = "0.1.0"
