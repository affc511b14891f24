"""``python -m sim.devices.mavlink``: serve a virtual MAVLink vehicle on 127.0.0.1 (``--help`` for its options)."""

import sys

from sim.devices.mavlink.cli import main

sys.exit(main())
