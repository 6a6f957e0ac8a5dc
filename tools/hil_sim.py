#!/usr/bin/env python3
"""The HIL simulator: `python tools/hil_sim.py --help` (the same as `redpar-hil run`)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from redpar_hil.cli import main

if __name__ == "__main__":
    sys.exit(main(default_command="run"))
