"""cofuse sim_imu service."""
