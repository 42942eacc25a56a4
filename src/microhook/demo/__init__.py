"""Demonstrations: the scripted four-stage expert and keyboard teleoperation."""
