"""``python -m sitl.crazyflie --vehicles N [--base-port 19850] [--mission FILE]``."""

import sys

from sitl.crazyflie.cli import main

sys.exit(main())
