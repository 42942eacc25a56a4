"""Rig side: the camera and stage interfaces a real rig implements, the simulated rig that
implements them, and the calibration of R_CR from stage moves. A closed-loop policy
controller and safety limits for a real rig are not built yet."""
