"""``microhook view``: episodes and replayed rollouts as Rerun recordings, read back with
Rerun's own reader (``rerun.chunk.RrdReader``)."""

import json

import numpy as np
import pytest

rerun_chunk = pytest.importorskip("rerun.chunk", reason="rerun-sdk is not installed")

from microhook.cli import main  # noqa: E402
from microhook.data.episode import Episode, GroundTruth, write_episode  # noqa: E402
from microhook.demo.expert import ExpertConfig, ExpertController  # noqa: E402
from microhook.evaluate.rollout import RolloutConfig, rollout  # noqa: E402
from microhook.evaluate.runner import ControllerSpec, rollout_row  # noqa: E402
from microhook.policy.untrained import throwaway_run  # noqa: E402
from microhook.sim.config import to_dict  # noqa: E402
from microhook.sim.geometry import rotation_camera_from_robot  # noqa: E402


def read_back(path):
    """Entity path -> {component column: values in cycle order} of a recording."""
    entities = {}
    for chunk in rerun_chunk.RrdReader(path).stream().to_chunks():
        if "cycle" not in chunk.timeline_names:
            continue
        batch = chunk.to_record_batch()
        cycles = batch.column("cycle").to_pylist()
        columns = entities.setdefault(chunk.entity_path, {})
        for name in batch.schema.names:
            if ":" in name:
                pairs = zip(cycles, batch.column(name).to_pylist(), strict=True)
                columns.setdefault(name, []).extend(pairs)
    return {
        entity: {
            name: [v for _, v in sorted(pairs, key=lambda p: p[0])] for name, pairs in cols.items()
        }
        for entity, cols in entities.items()
    }


def small_episode(t: int = 6) -> Episode:
    """A simulated episode of 6 cycles: threading and commands in {R} from cycle 3."""
    rng = np.random.default_rng(0)
    tip = np.cumsum(rng.normal(size=(t, 3)), axis=0)
    episode = Episode(
        images=rng.integers(0, 256, (t, 16, 16, 3), dtype=np.uint8),
        position_R=tip,
        threading=np.array([0, 0, 0, 1, 1, 1], np.uint8),
        command=rng.normal(size=(t, 3)),
        command_frame=np.array([0, 0, 0, 1, 1, 1], np.uint8),
        R_CR=rotation_camera_from_robot(np.deg2rad(30.0)),
        um_per_px=2.3,
        control_period_s=0.15,
        setup="standard",
        seed=3,
        needle="demo",
        source="sim-expert",
        success=True,
        outcome="success",
        gt=GroundTruth(
            tip_box=np.tile(np.array([1, 2, 3, 4], np.float32), (t, 1)),
            loop_box=np.tile(np.array([5, 6, 9, 9], np.float32), (t, 1)),
            tip_R=tip,
            loop_R=np.zeros((t, 3)),
            tip_defocus_um=np.zeros(t, np.float32),
            loop_defocus_um=np.zeros(t, np.float32),
            contact=np.array([0, 0, 1, 1, 1, 0], np.uint8),
            loop_pose="{}",
        ),
    )
    return episode


def test_an_episode_is_recorded_cycle_by_cycle(tmp_path):
    t = 6
    episode = small_episode(t)
    tip = episode.gt.tip_R
    path = tmp_path / "episode_0003.h5"
    write_episode(path, episode)
    assert main(["view", str(path)]) == 0
    recording = read_back(tmp_path / "episode_0003.rrd")
    assert len(recording["/camera/image"]["EncodedImage:blob"]) == t
    assert [v[0] for v in recording["/threading"]["Scalars:scalars"]] == [0, 0, 0, 1, 1, 1]
    assert [v[0] for v in recording["/contact"]["Scalars:scalars"]] == [0, 0, 1, 1, 1, 0]
    # Commands in the frame each was issued in: three in {C}, three in {R}.
    assert len(recording["/command/C"]["Scalars:scalars"]) == 3
    np.testing.assert_allclose(recording["/command/R"]["Scalars:scalars"], episode.command[3:])
    np.testing.assert_allclose(recording["/world/tip"]["Points3D:positions"][-1], [tip[-1]])
    assert len(recording["/camera/boxes"]["Boxes2D:half_sizes"]) == t


def test_a_real_recording_without_ground_truth_shows_the_stage_reading(tmp_path):
    episode = small_episode()
    episode.gt, episode.source = None, "teleop"
    write_episode(tmp_path / "real.h5", episode)
    assert main(["view", str(tmp_path / "real.h5"), "--out", str(tmp_path / "v.rrd")]) == 0
    recording = read_back(tmp_path / "v.rrd")
    tip = recording["/world/tip"]["Points3D:positions"]
    np.testing.assert_allclose(tip[-1], [episode.position_R[-1]])
    assert "/world/loop" not in recording and "/contact" not in recording


@pytest.fixture(scope="module")
def expert_rollouts(tmp_path_factory):
    """A rollouts.json and summary.json as ``microhook evaluate expert`` writes them, of
    Standard's first seed (hooked in about 100 cycles)."""
    out = tmp_path_factory.mktemp("eval")
    result = rollout(ExpertController(), "standard", 100_000, RolloutConfig(max_cycles=130))
    (out / "rollouts.json").write_text(json.dumps([rollout_row(result, None)]))
    summary = {"run": "expert", "needle": "eval", "max_cycles": 130}
    (out / "summary.json").write_text(json.dumps(summary | {"expert": to_dict(ExpertConfig())}))
    return out / "rollouts.json", result


def test_a_rollout_is_replayed_with_its_frames_threading_and_contact(expert_rollouts, tmp_path):
    path, saved = expert_rollouts
    assert saved.outcome == "success"
    out = tmp_path / "r.rrd"
    assert main(["view", str(path), "--rollout", "0", "--out", str(out)]) == 0
    recording = read_back(out)
    cycles = saved.cycles + 1
    assert len(recording["/camera/image"]["EncodedImage:blob"]) == cycles
    threading = [v[0] for v in recording["/threading"]["Scalars:scalars"]]
    assert threading.index(1.0) == saved.threading_cycle and sum(threading) > 0
    assert [bool(v[0]) for v in recording["/contact"]["Scalars:scalars"]] == saved.contact
    np.testing.assert_allclose(
        recording["/world/tip"]["Points3D:positions"][-1], [saved.positions_R[-1]]
    )
    assert len(recording["/command/C"]["Scalars:scalars"]) == saved.cycles
    assert "/camera/attention" not in recording  # the expert has none


def test_a_policy_rollout_records_its_attention_and_progress(tmp_path):
    run = throwaway_run(tmp_path / "run", input_size=112, dim=32, feedforward=64, heads=4)
    result = rollout(
        ControllerSpec("policy", str(run)).build(), "standard", 100_000, RolloutConfig(max_cycles=8)
    )
    (tmp_path / "rollouts.json").write_text(json.dumps([rollout_row(result, None)]))
    summary = {"run": str(run), "needle": "eval", "max_cycles": 8, "executed_steps": 2}
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    assert main(["view", str(tmp_path / "rollouts.json"), "--rollout", "0"]) == 0
    recording = read_back(tmp_path / "rollout_0.rrd")
    attention = recording["/camera/attention"]["Image:buffer"]
    assert len(attention) == 4  # a call every 2 cycles, 8 cycles
    assert len(recording["/progress"]["Scalars:scalars"]) == 4


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ([], "needs --rollout N"),
        (["--rollout", "5"], "--rollout 5: expected 0 to 0"),
        (["--rollout", "0", "--run", "nowhere"], "nowhere: not a training run"),
    ],
)
def test_bad_rollout_arguments_are_refused_clearly(expert_rollouts, args, message, capsys):
    path, _ = expert_rollouts
    assert main(["view", str(path), *args]) == 2
    assert message in capsys.readouterr().err


def test_rollouts_without_a_summary_need_the_run_named(tmp_path, capsys):
    (tmp_path / "rollouts.json").write_text(
        json.dumps([{"setup": "standard", "seed": 1, "outcome": "success", "cycles": 3}])
    )
    assert main(["view", str(tmp_path / "rollouts.json"), "--rollout", "0"]) == 2
    assert "field 'run' is missing; name the controller with --run" in capsys.readouterr().err
