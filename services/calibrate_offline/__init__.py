"""`cofuse calibrate-offline`: fit the path-loss model from a recording with ground truth."""
