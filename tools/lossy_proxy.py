#!/usr/bin/env python3
"""The lossy UDP proxy from a checkout: ``python tools/lossy_proxy.py --target HOST:PORT ...``. The proxy itself is
``sitl_plant/lossy_proxy.py`` (installed with the package as ``vtol-lossy-proxy``); see its docstring."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # (the checkout, when the package is not installed)

from sitl_plant.lossy_proxy import main

if __name__ == "__main__":
    sys.exit(main())
