"""flapwing_sim."""
