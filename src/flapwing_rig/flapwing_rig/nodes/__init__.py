"""flapwing_rig.nodes."""
