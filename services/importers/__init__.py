"""`cofuse import`: turn public RSS data sets into cofuse recordings (docs/recording-format.md)."""
