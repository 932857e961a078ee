"""A simulated LP-19 machine on the CAN bus: valves, cylinders, position sensors, scripted operators."""
