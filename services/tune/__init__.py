"""`cofuse tune`: tracking settings chosen from a recording with ground truth (docs/tuning.md)."""
