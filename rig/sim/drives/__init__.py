"""Drive models: what sits between the position demand and the MuJoCo actuators."""
