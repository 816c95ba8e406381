"""`cofuse record`: a live pipeline's traffic written as a recording (see cli.py)."""
