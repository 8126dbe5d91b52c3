"""Radio bridge: fans setpoints out to Crazyflies through cflib (issue: real drones)."""
