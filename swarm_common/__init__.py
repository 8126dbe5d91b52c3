"""What every Predictive Swarm process agrees on: scenario schema, world, dynamics, metrics, run record."""
