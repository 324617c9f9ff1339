"""``python -m sitl.mavlink --vehicles N [--base-port P] [--lockstep] [--period T]``."""

import sys

from sitl.mavlink.serve import main

sys.exit(main())
