"""flapwing_rig."""
