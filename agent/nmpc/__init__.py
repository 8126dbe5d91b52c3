"""The predictive swarm model: cost terms, problem builder, solver cache, local controller."""
