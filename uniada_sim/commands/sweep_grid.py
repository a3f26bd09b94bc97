"""The sweep's grids (kept apart so that building ``--help`` imports nothing heavy)."""

DEFAULT_EPS = (0.5, 1.0, 2.0, 4.0, 8.0)
#: ``--full``: the grid meant for a cluster (``--backend ray``), 50 paired episodes per cell
FULL_VICTIMS = ("highway-pilotnet", "highway-cilrs", "racetrack-pilotnet")
FULL_METHODS = ("uniada", "uniequal", "single-steer", "deepmaneuver", "fgsm-online", "noise")
#: the default: (victims, methods, eps, episodes), measured to finish within 15 min on 2 cores
SMALL = (("highway-pilotnet",), ("uniada", "fgsm-online", "noise"), (2.0, 4.0, 8.0), 10)
