"""Ground truth from outside the vehicles and the sensor bridge that turns it into swarm sensors."""
