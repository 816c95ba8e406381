"""cofuse attitude service."""
