"""cofuse up: the whole pipeline on simulated hardware, one process per service."""
