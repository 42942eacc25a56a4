"""Closed-loop evaluation: rollouts in the simulator, metrics, tables and the report."""
