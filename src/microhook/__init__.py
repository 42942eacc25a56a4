"""MicroHook: simulate, demonstrate, train and evaluate needle-micro-loop hooking policies.

Data flows through the sub-packages in this order: ``sim`` (the microscope rig in
software) -> ``demo`` (scripted expert, teleoperation) -> ``data`` (episodes, datasets,
feature cache) -> ``policy`` (backbones, MicroHookACT, baselines) -> ``train`` ->
``evaluate`` (closed-loop rollouts, metrics, report); ``robot`` drives a real rig.
Imports go the other way, each room importing only those below it: sim, data, demo,
policy, train, evaluate, with robot above policy (demonstrations are written in data's
episode format); ``files``, ``overrides``, ``devices``, ``workers`` (process pools) and
``control`` (the closed-loop controller interface) serve them all
(``tests/test_architecture.py``).
Importing the package registers the Gymnasium environment ``microhook/Hooking-v0``.
"""

__version__ = "0.1.0"

from microhook.sim.registration import register_envs as _register_envs

_register_envs()
