"""Motion-capture bridge: publishes drone states from a mocap system (issue: real drones)."""
