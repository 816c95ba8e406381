"""`cofuse fuse`: the live cooperative EKF, RSS batches and attitude in, one Estimate per formation
per beacon round out (see cli.py)."""
