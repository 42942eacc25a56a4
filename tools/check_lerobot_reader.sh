#!/usr/bin/env bash
# Load a `microhook export lerobot` dataset with LeRobot's own reader and compare what it
# returns with the HDF5 episodes: features, shapes, fps, a decoded frame pixel for pixel,
# state, action, task, and an ACT-style action chunk through delta_timestamps.
# LeRobot lives in its own venv (it pins torch < 2.11, torchcodec, datasets, ...); this
# checkout's .venv (with '.[lerobot]' or '.[dev]') collects and exports. torchcodec,
# LeRobot's default video backend, loads the system's FFmpeg libraries
# (apt-get install ffmpeg). The install takes minutes and a few GB (CUDA torch).
# Usage: tools/check_lerobot_reader.sh [LEROBOT_VENV]   (default /tmp/lerobot-venv)
set -euo pipefail
cd "$(dirname "$0")/.."
venv=${1:-/tmp/lerobot-venv}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

if [ ! -x "$venv/bin/python" ] || ! "$venv/bin/python" -c "import lerobot" 2>/dev/null; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q "lerobot==0.4.4"  # with a torch it accepts, from PyPI
fi

.venv/bin/microhook collect --episodes 2 --out "$work/episodes" >/dev/null 2>&1
.venv/bin/microhook export lerobot "$work/episodes" --out "$work/dataset"
.venv/bin/python - "$work" <<'PY'
import sys
from pathlib import Path

import numpy as np

from microhook.data.episode import episode_paths, read_episode

work = Path(sys.argv[1])
eps = [read_episode(p) for p in episode_paths(work / "episodes")]
ep = eps[1]
cmd_c = np.where(ep.command_frame[:, None] == 1, ep.command @ ep.R_CR.T, ep.command)
np.savez(
    work / "expected.npz",
    start=eps[0].n_frames,
    frame=ep.images[5],
    state=ep.position_R,
    action=cmd_c,
    threading=ep.threading,
)
PY
"$venv/bin/python" - "$work" <<'PY'
import sys
from pathlib import Path

import numpy as np
import torch

import lerobot
from lerobot.datasets.lerobot_dataset import LeRobotDataset

work = Path(sys.argv[1])
want = np.load(work / "expected.npz")
root = work / "dataset"
print(f"lerobot {lerobot.__version__}, torch {torch.__version__}")
ds = LeRobotDataset(repo_id="microhook/check", root=root)
print(f"backend {ds.video_backend}, fps {ds.fps}, {ds.num_episodes} episodes, {len(ds)} frames")
assert ds.fps == 7 and ds.num_episodes == 2
assert ds.meta.camera_keys == ["observation.images.microscope"]
start = int(want["start"])
item = ds[start + 5]  # episode 1, frame 5
image = item["observation.images.microscope"]
assert tuple(image.shape) == (3, 384, 384), image.shape
pixels = (image * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
assert np.array_equal(pixels, want["frame"]), "decoded frame differs"
assert item["episode_index"].item() == 1 and item["frame_index"].item() == 5
np.testing.assert_allclose(item["observation.state"].numpy(), want["state"][5], rtol=1e-6)
np.testing.assert_allclose(item["action"].numpy(), want["action"][5], rtol=1e-5, atol=1e-4)
assert item["threading"].item() == want["threading"][5]
assert item["task"] == "Hook the needle through the micro-loop.", item["task"]
assert set(ds.meta.stats) >= {"observation.images.microscope", "observation.state", "action"}
print("frame, state, action, task, stats: ok")

k = 10  # an ACT chunk: the next k actions, padded past the episode's end
chunked = LeRobotDataset(
    repo_id="microhook/check", root=root, delta_timestamps={"action": [i / ds.fps for i in range(k)]}
)
last = chunked[start - 3]  # 3 frames before episode 0 ends
assert tuple(last["action"].shape) == (k, 3)
assert last["action_is_pad"].tolist() == [False] * 3 + [True] * (k - 3)
print("delta_timestamps chunk and padding: ok")

pyav = LeRobotDataset(repo_id="microhook/check", root=root, video_backend="pyav")
assert torch.equal(pyav[start + 5]["observation.images.microscope"], image)
print("pyav backend, same pixels: ok")
print("PASS")
PY
