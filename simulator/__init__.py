"""Simulated drones: physics of the swarm and the quick single-process flight loop."""
