"""cofuse router service."""
