"""`cofuse replay`: a recording published into a live pipeline, paced by its timestamps (see
cli.py)."""
