"""`cofuse montecarlo`: the Monte Carlo study of the cooperative EKF against the posterior CRB."""
