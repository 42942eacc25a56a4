"""Expert corrections: the watching expert takes over when the policy goes wrong."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from microhook.control import ChunkOutput, Controller
from microhook.data.episode import read_episode, write_episode
from microhook.data.targets import action_chunks, progress_labels
from microhook.demo.collect import command_to_camera
from microhook.demo.corrections import InterventionConfig, correct_rollout
from microhook.demo.expert import ExpertConfig, ScriptedExpert
from microhook.sim.contact import SUCCESS
from microhook.sim.env import HookingEnv


class BlindToContact(Controller):
    """Approaches and aligns like the expert but never sees the rim deflect, so it never
    switches to threading: the failure the corrections are for. It reads the ground truth
    from the observation's info, one command per cycle."""

    def __init__(self, env: HookingEnv, seed: int) -> None:
        super().__init__(executed_steps=1)
        self.env, self.seed = env, seed
        self.config = replace(ExpertConfig(), contact_cue_px=np.inf)

    def start(self, rollout: int) -> None:
        env = self.env
        self.expert = ScriptedExpert(self.config, env.R_CR, env.setup.optics, self.seed)

    def predict_action_chunks(self, observations, rollouts) -> list[ChunkOutput]:
        (observation,) = observations
        command = self.expert.act(observation["info"])
        return [ChunkOutput(command_to_camera(self.env, command)[None])]


class Frozen(Controller):
    """Never moves."""

    def __init__(self) -> None:
        super().__init__(executed_steps=2)

    def predict_action_chunks(self, observations, rollouts) -> list[ChunkOutput]:
        return [ChunkOutput(np.zeros((10, 3))) for _ in observations]


def test_expert_takes_over_at_a_missed_switch_and_its_part_is_a_valid_episode(tmp_path):
    env = HookingEnv("standard", needle="demo")
    result = correct_rollout(BlindToContact(env, seed=3), env, seed=3)
    assert result.trigger == "switch"
    assert result.outcome == SUCCESS
    episode = result.episode
    assert episode is not None and episode.source == "sim-correction"
    # Recorded from the take-over on: the first command already threads, along R's Z.
    assert episode.threading[0] == 1 and episode.command_frame[0] == 1
    assert result.takeover_cycle is not None and result.takeover_cycle > 20
    path = tmp_path / "correction_0000.h5"
    write_episode(path, episode)
    loaded = read_episode(path)
    chunks, mask = action_chunks(loaded.position_R, loaded.R_CR)
    assert np.isfinite(chunks).all() and mask[0].all()
    assert progress_labels(loaded.position_R, loaded.threading)[0] == 0.0


def test_a_policy_that_does_not_move_is_taken_over_as_stalled():
    env = HookingEnv("standard", needle="demo")
    config = InterventionConfig(stall_cycles=6)
    result = correct_rollout(Frozen(), env, seed=1, config=config)
    assert result.trigger == "stalled"
    # The window must fill before a stall is seen, and the expert then drives from there.
    assert result.takeover_cycle == 6
    episode = result.episode
    assert episode is not None and episode.threading[0] == 0
    assert np.linalg.norm(episode.position_R[-1] - episode.position_R[0]) > 100.0


def test_a_policy_that_threads_by_itself_is_not_taken_over():
    env = HookingEnv("standard", needle="demo")
    policy = BlindToContact(env, seed=4)
    policy.config = ExpertConfig()  # sees the contact and threads as the expert does
    result = correct_rollout(policy, env, seed=4)
    assert result.trigger is None and result.episode is None
    assert result.outcome == SUCCESS


def test_no_takeover_leaves_no_episode():
    env = HookingEnv("standard", needle="demo", max_cycles=5)
    config = InterventionConfig(stall_cycles=50)
    result = correct_rollout(Frozen(), env, seed=1, config=config)
    assert result.trigger is None and result.episode is None
    assert result.outcome == "time_limit"
