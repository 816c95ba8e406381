"""`cofuse bench`: performance benchmarks (not tests) of the estimation core."""
