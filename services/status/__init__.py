"""cofuse status: every running service of a site with its health counters, in one table."""
