"""`cofuse calibrate`: the live path-loss calibration, RSS of links of known length in, the
current model out to every fuser, late joiners included (see cli.py)."""
