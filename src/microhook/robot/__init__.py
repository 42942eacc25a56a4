"""Real rig: camera and stage interfaces, the 150 ms control loop, safety and calibration."""
