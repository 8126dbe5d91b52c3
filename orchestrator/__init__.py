"""Starts runs, records them, runs the centralized NMPC for comparison; home of the `swarm` CLI."""
