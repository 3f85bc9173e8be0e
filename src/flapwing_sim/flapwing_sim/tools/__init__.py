"""flapwing_sim.tools."""
