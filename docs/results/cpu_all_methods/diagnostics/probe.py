"""Can the cached frozen features tell the in-plane tip-loop offset near focus?

A translation-equivariant probe (convolutions, attention pooling) trained on the
offset of near-focus training frames, scored on the validation frames (usage:
probe.py DEMOS [config_field=int ...])."""

import sys
from pathlib import Path

import h5py
import numpy as np
import torch
from torch import nn

from microhook.data.dataset import DatasetConfig, EpisodeDataset
from microhook.data.feature_cache import FeatureCache
from microhook.policy.configuration_microhook import preset
from microhook.train.trainer import backbone_for, cached_features

torch.manual_seed(0)
data = Path(sys.argv[1])
cfg = preset("cpu")
for k, v in (a.split("=") for a in sys.argv[2:]):
    cfg = cfg.replace(**{k: int(v)})
bb = backbone_for(cfg)


def load(split):
    ds = EpisodeDataset(data, split, DatasetConfig(val_episodes=5))
    feats = cached_features(bb, ds, 0, 0, FeatureCache(), progress=False)[0]
    tg = ds.targets()
    offs = []
    for path in ds.episodes:
        f = h5py.File(path)
        R = f.attrs["R_CR"]
        offs.append((f["gt/tip_R"][:] - f["gt/loop_R"][:]) @ R.T)
    off = np.stack([offs[e][t] for e, t in zip(tg["episode"], tg["frame"], strict=True)])
    sel = (tg["threading"] == 0) & (off[:, 2] > -300) & (off[:, 2] < 0)
    return torch.from_numpy(
        np.asarray(feats[np.flatnonzero(sel)], dtype=np.float32)
    ), torch.from_numpy(off[sel, :2].astype(np.float32))


Xtr, Ytr = load("train")
Xva, Yva = load("val")
print("train", len(Xtr), "val", len(Xva), "val target std", Yva.std(0))
C = Xtr.shape[1]
h, w = Xtr.shape[2:]


class Net(nn.Module):
    def __init__(self):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(C, 64, 1),
            nn.ReLU(),
            nn.Conv2d(64, 64, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(64, 64, 3, padding=1),
            nn.ReLU(),
        )
        self.value = nn.Conv2d(64, 2, 1)
        self.logit = nn.Conv2d(64, 1, 1)

    def forward(self, x):
        z = self.body(x)
        a = self.logit(z).flatten(2).softmax(-1)
        return (self.value(z).flatten(2) * a).sum(-1)


net = Net()
opt = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=1e-2)
for ep in range(60):
    perm = torch.randperm(len(Xtr))
    for i in range(0, len(Xtr), 64):
        b = perm[i : i + 64]
        loss = (net(Xtr[b]) - Ytr[b]).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    if ep % 10 == 9:
        with torch.no_grad():
            tr = (net(Xtr) - Ytr).abs().mean(0)
            va = (net(Xva) - Yva).abs().mean(0)
        print(
            ep,
            "train MAE",
            tr.numpy().round(2),
            "val MAE",
            va.numpy().round(2),
            "val zero-pred MAE",
            (Yva - Ytr.median(0).values).abs().mean(0).numpy().round(2),
        )
