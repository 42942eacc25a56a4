"""Registers the simulator with Gymnasium (done once, on ``import microhook``)."""

import gymnasium


def register_envs() -> None:
    """Register ``microhook/Hooking-v0`` unless it is registered already."""
    if "microhook/Hooking-v0" not in gymnasium.registry:
        gymnasium.register(
            id="microhook/Hooking-v0",
            entry_point="microhook.sim.env:HookingEnv",
            disable_env_checker=False,
        )
