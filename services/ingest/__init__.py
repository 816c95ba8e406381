"""cofuse ingest service."""
