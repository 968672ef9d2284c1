#!/usr/bin/env python3
"""The peer of `apr bench train-step`: one FCGF ResUNetBN2C (32-d) + APR(a) training step in PyTorch +
MinkowskiEngine 0.5.4 on the CPU, on the same pair of KITTI scans, timed as data / forward / backward /
optimiser (medians; `encoder fwd`, the two encoder passes alone, is part of `forward`). Run it right before or after `apr bench train-step SOURCE TARGET` so the ratio
comes from one session:

    SL=$PEERS_ROOT/syslibs/usr/lib/x86_64-linux-gnu LD_LIBRARY_PATH=$SL/openblas-pthread:$SL \\
    OMP_NUM_THREADS=2 $PEERS_ROOT/venv/bin/python crates/apr-train/benches/peer_train_step.py \\
        ../shared/data/kitti-00/sequences/00/velodyne/000010.bin \\
        ../shared/data/kitti-00/sequences/00/velodyne/000010.bin --repeats 5

($PEERS_ROOT: the folder where the peers' setup scripts `install_all.sh` and `build_me.sh` put the
venv with torch and ME; docs/REFERENCES.md, 'Peer benchmarks'.)

What one step does, as in apr's `train_step` with the bench's defaults (FCGF's hardest-contrastive
trainer and FCGF_APR's `GenerativePairTrainer`; docs/REFERENCES.md, 'Protocol by protocol'): both
scans voxelised at 0.3 m (one point per voxel, the feature a constant 1); positives = voxel pairs within
0.45 m under the identity pose (the two scans are one frame here); the encoder on the source, then on
the target (FCGF runs it twice); the hardest-contrastive loss (1024 positives, 256 hardest-negative
candidates per cloud, margins 0.1 / 1.4, false negatives masked); the APR(a) decoder
(Linear 32→512, ReLU, BN, Linear 512→256, ReLU, BN, Linear 256→12, ReLU) on each cloud's features, the
4 offsets per voxel fused onto the voxel corners, and the squared Chamfer distance to the key frame's
raw points (its own APC, as apr's bench without --source-apc) with nearest neighbours from scipy's
cKDTree (no gradient through the argmin, as chamferdist); L = L_ML + 2e-3·ΣCD + 2e-5·Σ mean‖Δ‖²; SGD
(lr 0.1, momentum 0.8, weight decay 1e-4). Unlike apr's bench, no augmentation is drawn (apr's data
time includes its rotation and scaling, a few ms).
"""
import argparse
import time

import numpy as np
import torch
import torch.nn as nn
import MinkowskiEngine as ME
import MinkowskiEngine.MinkowskiFunctional as MEF
from scipy.spatial import cKDTree

VOXEL = 0.3
POS_RADIUS = 0.45


def read(path):
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3].copy()


class Block(nn.Module):
    def __init__(self, c, bn_momentum):
        super().__init__()
        self.conv1 = ME.MinkowskiConvolution(c, c, kernel_size=3, stride=1, dimension=3)
        self.norm1 = ME.MinkowskiBatchNorm(c, momentum=bn_momentum)
        self.conv2 = ME.MinkowskiConvolution(c, c, kernel_size=3, stride=1, dimension=3)
        self.norm2 = ME.MinkowskiBatchNorm(c, momentum=bn_momentum)

    def forward(self, x):
        out = MEF.relu(self.norm1(self.conv1(x)))
        out = self.norm2(self.conv2(out))
        return MEF.relu(out + x)


class ResUNetBN2C(nn.Module):
    CH = [32, 64, 128, 256]
    TR = [64, 64, 64, 128]

    def __init__(self, out_channels=32, bn_momentum=0.05):
        super().__init__()
        ch, tr = self.CH, self.TR
        conv = lambda i, o, k, s: ME.MinkowskiConvolution(i, o, kernel_size=k, stride=s, dimension=3)
        convtr = lambda i, o: ME.MinkowskiConvolutionTranspose(i, o, kernel_size=3, stride=2, dimension=3)
        bn = lambda c: ME.MinkowskiBatchNorm(c, momentum=bn_momentum)
        self.conv1, self.norm1, self.block1 = conv(1, ch[0], 5, 1), bn(ch[0]), Block(ch[0], bn_momentum)
        self.conv2, self.norm2, self.block2 = conv(ch[0], ch[1], 3, 2), bn(ch[1]), Block(ch[1], bn_momentum)
        self.conv3, self.norm3, self.block3 = conv(ch[1], ch[2], 3, 2), bn(ch[2]), Block(ch[2], bn_momentum)
        self.conv4, self.norm4, self.block4 = conv(ch[2], ch[3], 3, 2), bn(ch[3]), Block(ch[3], bn_momentum)
        self.conv4_tr, self.norm4_tr, self.block4_tr = convtr(ch[3], tr[3]), bn(tr[3]), Block(tr[3], bn_momentum)
        self.conv3_tr, self.norm3_tr, self.block3_tr = (
            convtr(ch[2] + tr[3], tr[2]), bn(tr[2]), Block(tr[2], bn_momentum))
        self.conv2_tr, self.norm2_tr, self.block2_tr = (
            convtr(ch[1] + tr[2], tr[1]), bn(tr[1]), Block(tr[1], bn_momentum))
        self.conv1_tr = conv(ch[0] + tr[1], tr[0], 1, 1)
        self.final = ME.MinkowskiConvolution(tr[0], out_channels, kernel_size=1, stride=1, bias=True,
                                             dimension=3)

    def forward(self, x):
        s1 = MEF.relu(self.block1(self.norm1(self.conv1(x))))
        s2 = MEF.relu(self.block2(self.norm2(self.conv2(s1))))
        s4 = MEF.relu(self.block3(self.norm3(self.conv3(s2))))
        s8 = MEF.relu(self.block4(self.norm4(self.conv4(s4))))
        out = MEF.relu(self.block4_tr(self.norm4_tr(self.conv4_tr(s8))))
        out = MEF.relu(self.block3_tr(self.norm3_tr(self.conv3_tr(ME.cat(out, s4)))))
        out = MEF.relu(self.block2_tr(self.norm2_tr(self.conv2_tr(ME.cat(out, s2)))))
        out = MEF.relu(self.conv1_tr(ME.cat(out, s1)))
        out = self.final(out)
        return out.F / torch.norm(out.F, p=2, dim=1, keepdim=True)


class Decoder(nn.Module):
    def __init__(self, c_in=32, hidden=(512, 256), phi=4, bn_momentum=0.05):
        super().__init__()
        layers, w = [], c_in
        for h in hidden:
            layers += [nn.Linear(w, h), nn.ReLU(), nn.BatchNorm1d(h, momentum=bn_momentum)]
            w = h
        layers += [nn.Linear(w, 3 * phi), nn.ReLU()]
        self.net = nn.Sequential(*layers)
        self.phi = phi

    def forward(self, f):
        return self.net(f)


def hardest_contrastive(f0, f1, pos, rng, num_pos=1024, num_hn=256, pos_margin=0.1, neg_margin=1.4):
    n0, n1 = len(f0), len(f1)
    sel = pos[rng.choice(len(pos), min(num_pos, len(pos)), replace=False)]
    hn0 = torch.from_numpy(rng.choice(n0, min(num_hn, n0), replace=False))
    hn1 = torch.from_numpy(rng.choice(n1, min(num_hn, n1), replace=False))
    p0, p1 = torch.from_numpy(sel[:, 0]), torch.from_numpy(sel[:, 1])
    pos_keys = pos[:, 0] * n1 + pos[:, 1]
    d01 = torch.cdist(f0[p0], f1[hn1]).clamp_min(1e-7)
    d10 = torch.cdist(f1[p1], f0[hn0]).clamp_min(1e-7)
    # A candidate that is itself a positive of the anchor is not a negative (FCGF's hash + isin).
    mask01 = torch.from_numpy(~np.isin(sel[:, 0][:, None] * n1 + hn1.numpy()[None, :], pos_keys))
    mask10 = torch.from_numpy(~np.isin(hn0.numpy()[None, :] * n1 + sel[:, 1][:, None], pos_keys))
    neg0 = torch.where(mask01, d01, torch.full_like(d01, 1e9)).min(1).values
    neg1 = torch.where(mask10, d10, torch.full_like(d10, 1e9)).min(1).values
    pos_loss = (torch.norm(f0[p0] - f1[p1], dim=1) - pos_margin).clamp_min(0).pow(2).mean()
    neg_loss = ((neg_margin - neg0).clamp_min(0).pow(2).mean() + (neg_margin - neg1).clamp_min(0).pow(2).mean()) / 2
    return pos_loss + neg_loss


def chamfer(points, target, target_tree):
    p = points.detach().numpy()
    _, i_fwd = target_tree.query(p, k=1, workers=2)
    _, i_bwd = cKDTree(p).query(target.numpy(), k=1, workers=2)
    fwd = (points - target[torch.from_numpy(i_fwd)]).pow(2).sum(1).mean()
    bwd = (target - points[torch.from_numpy(i_bwd)]).pow(2).sum(1).mean()
    return fwd + bwd


def prepare(path):
    raw = read(path)
    coords, idx = ME.utils.sparse_quantize(np.floor(raw / VOXEL).astype(np.int32), return_index=True)
    return raw, np.asarray(coords), np.asarray(idx)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("source")
    ap.add_argument("target")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(2)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    encoder, decoder = ResUNetBN2C(), Decoder()
    params = list(encoder.parameters()) + list(decoder.parameters())
    opt = torch.optim.SGD(params, lr=0.1, momentum=0.8, weight_decay=1e-4)
    times = {k: [] for k in ("data", "forward", "backward", "optimiser", "step", "encoder fwd")}
    for rep in range(args.repeats + 1):
        t = time.perf_counter()
        (raw0, c0, i0), (raw1, c1, i1) = prepare(args.source), prepare(args.target)
        xyz0, xyz1 = raw0[i0], raw1[i1]
        pos = []
        for a, nbrs in enumerate(cKDTree(xyz1).query_ball_point(xyz0, POS_RADIUS, workers=2)):
            pos.extend((a, b) for b in nbrs)
        pos = np.asarray(pos, dtype=np.int64)
        x0 = ME.SparseTensor(torch.ones(len(c0), 1), ME.utils.batched_coordinates([c0]))
        x1 = ME.SparseTensor(torch.ones(len(c1), 1), ME.utils.batched_coordinates([c1]))
        targets = [torch.from_numpy(raw0), torch.from_numpy(raw1)]
        trees = [cKDTree(raw0), cKDTree(raw1)]
        t_data = time.perf_counter() - t

        t = time.perf_counter()
        f0, f1 = encoder(x0), encoder(x1)
        t_enc = time.perf_counter() - t
        loss = hardest_contrastive(f0, f1, pos, rng)
        for f, c, target, tree in ((f0, c0, targets[0], trees[0]), (f1, c1, targets[1], trees[1])):
            out = decoder(f)
            corner = torch.from_numpy(c.astype(np.float32) * VOXEL).repeat(1, decoder.phi)
            offsets = out * VOXEL
            points = (corner + offsets).reshape(-1, 3)
            loss = loss + 2e-3 * chamfer(points, target, tree) + 2e-5 * offsets.reshape(-1, 3).pow(2).sum(1).mean()
        t_fwd = time.perf_counter() - t

        t = time.perf_counter()
        opt.zero_grad()
        loss.backward()
        t_bwd = time.perf_counter() - t
        t = time.perf_counter()
        opt.step()
        t_opt = time.perf_counter() - t
        if rep == 0:
            print(f"{args.source} + {args.target}: {len(c0)} + {len(c1)} voxels at {VOXEL} m, {len(pos)} positive "
                  f"pairs; ResUNetBN2C 32-d ({sum(p.numel() for p in encoder.parameters())} encoder parameters) "
                  f"+ MLP decoder; torch {torch.__version__}, MinkowskiEngine {ME.__version__}, "
                  f"{torch.get_num_threads()} threads; {args.repeats} repeats; loss {loss.item():.4f}")
            continue  # warm-up
        for k, v in zip(times, (t_data, t_fwd, t_bwd, t_opt, t_data + t_fwd + t_bwd + t_opt, t_enc)):
            times[k].append(v)
    for k, v in times.items():
        print(f"{k:12s} median {1e3 * float(np.median(v)):9.1f} ms")


if __name__ == "__main__":
    main()
