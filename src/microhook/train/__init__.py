"""Training loops, checkpoints and resumable runs for the policies in ``microhook.policy``."""
