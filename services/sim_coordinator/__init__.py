"""cofuse sim_coordinator service."""
