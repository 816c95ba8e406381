"""cofuse viz: the Rerun logger of a running pipeline."""
