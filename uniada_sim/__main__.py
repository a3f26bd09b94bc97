"""``python -m uniada_sim``: the same as the ``uniada-sim`` command."""
import sys

from uniada_sim.entry import main

sys.exit(main())
