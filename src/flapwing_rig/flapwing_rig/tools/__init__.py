"""flapwing_rig.tools."""
