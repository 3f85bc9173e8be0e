"""flapwing_sim.nodes."""
