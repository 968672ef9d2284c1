#!/usr/bin/env python3
"""The peer of `apr train --config configs/fcgf-synth.toml`, pretrain stage: the same FCGF training
recipe as a short loop in PyTorch + MinkowskiEngine 0.5.4 on the CPU, validated like apr's trainer,
so the two learning curves can be compared step for step (`compare_curves.py` next to this file
prints them side by side with `models/fcgf-synth/metrics.jsonl`, apr's curve of that recipe).

    # the pair lists, by the rule of the recipe's [data.pairs] (start position 0, fixed step 5):
    apr distill --root data/synth --sequences 0,1,2,3 --min-dist 5 --max-dist 20 --start 0 --stride 5 \\
        --out $PEERS_ROOT/synth_train_5_20.csv          # 155 pairs on `apr synth ... --seed 0` data
    apr distill --root data/synth --sequences 4 --min-dist 5 --max-dist 20 --start 0 --stride 5 \\
        --out $PEERS_ROOT/synth_val_5_20.csv            # 35 pairs; the 12 validated are picked here
    SL=$PEERS_ROOT/syslibs/usr/lib/x86_64-linux-gnu LD_LIBRARY_PATH=$SL/openblas-pthread:$SL \\
    OMP_NUM_THREADS=2 $PEERS_ROOT/venv/bin/python crates/apr-train/benches/peer_train_loop.py \\
        --root data/synth --train-pairs $PEERS_ROOT/synth_train_5_20.csv \\
        --val-pairs $PEERS_ROOT/synth_val_5_20.csv --out $PEERS_ROOT/peer_fcgf_synth.jsonl
    python3 crates/apr-train/benches/compare_curves.py models/fcgf-synth/metrics.jsonl \\
        $PEERS_ROOT/peer_fcgf_synth.jsonl

($PEERS_ROOT: the folder where the peers' setup scripts `install_all.sh` and `build_me.sh` put the
venv with torch and ME, docs/REFERENCES.md 'Peer benchmarks';
`--self-test` checks the port of apr's random streams against the test vectors of rand_chacha and
rand 0.10 and needs numpy only.) Those two `apr distill` runs give exactly the pairs apr's trainer
distils itself for the stage (same rule, seed 0, sequences in the config's order; the window is
10·ψ·α = 300 frames and full APC neighbourhoods are required in both).

What the loop does, matched to apr-train (file:line of the code it mirrors):
* Model: ResUNetBN2C of `peer_train_step.py` at half width (channels 16-32-64-128, tr 32-32-32-64,
  conv1 5³, 32-d, BN momentum 0.05 = torch's weight of the new batch statistic, as apr-sparse's
  norm.rs:5-7, unbiased running variance), rows normalised as x/√(Σx² + 1e-12)
  (apr-sparse functional.rs:54). `--init rust` (default) writes apr's exact initial weights
  (apr-sparse init.rs:27: per variable a ChaCha8 stream seeded by derive(seed, Init) ^ FNV-1a of
  `encoder.<ME state_dict key>`, U(-b, b), b = 1/√(C·K³), C = C_in or C_out for transposed,
  conv.rs:371); `--init torch` keeps ME's own (same law, torch's generator, seed 0).
* Data (data.rs:9-20, 252-333; kitti.rs:180; sequence.rs:176-200): LiDAR poses Tr⁻¹·P·Tr
  (rotations projected onto SO(3) as apr_cloud::pose_from_rows), ground truth M = P(t1)⁻¹·P(t0)
  (data.rs:456); both key frames cut to |p| < 40 m around their own sensor before anything else
  (data.rs:215, 268); per pair, from the pair's stream: a yaw θ = 30°·(u − ½) per cloud (three axis
  draws are consumed first, as augment.rs:151-178), centring t = −R·mean(cut frame), then the pair's
  scale (coin < 0.95 ⇒ U[0.8, 1.2], else 1) on both clouds, on M's translation and on the positive
  radius; M ← T1·M·T0⁻¹; voxelisation after augmentation, floor(p/0.3) in f32, first point per voxel
  in first-occurrence order; positives = all (source, target) voxel pairs with ‖M·r0 − r1‖ ≤
  1.5·0.3·s m (f32, closest first per source, apr-decoder pairs.rs:15); input features
  1 + N(0, 0.01²) per cloud with probability 0.95 (augment.rs:193).
* Batch (trainer.rs:575-647, model.rs:181-230): 2 pairs a step; a pair with fewer than 300 positives
  is dropped from its batch (a batch left empty is a skipped step: no update, the step still
  counts); the encoder runs once on both sources (one sparse tensor, batch index 0/1, one set of BN
  statistics) and once on both targets; ONE hardest-contrastive loss on the stacked features with
  1024·B positives and 256·B candidates per side (B = usable pairs), positives of both pairs stacked
  with row offsets, exactly apr-decoder contrastive.rs:188-303: candidates drawn before positives, hardest
  negative = argmin over the candidates (f64, no gradient), a hardest negative that is itself a
  positive pair is dropped (not replaced), pos = mean relu(‖f0 − f1‖² − 0.1), neg = mean of
  relu(1.4 − √(d² + 1e-7))² per side, averaged over the sides (an empty side counts 0).
  (peer_train_step.py differs from apr here: it squares relu(‖f0 − f1‖ − 0.1) and masks false
  negatives before the min; this loop uses apr's/FCGF's form.) A non-finite loss or gradient skips
  the step and restores the BN running statistics (trainer.rs:104-168).
* Order (trainer.rs:483-495, 651-712): each epoch the stage's pairs are shuffled, truncated to 64,
  and taken 2 per step (32 steps an epoch); SGD lr 0.5, momentum 0.8, weight decay 1e-4 on every
  trainable parameter, PyTorch semantics (optim.rs:1-18); lr of the step with 0-based index i in the
  stage (optim.rs:62-81): 0.5·(i+1)/32 for i < 32, then 0.005 + 0.495·(1 + cos(π·min(1,
  (i − 32)/(S − 33))))/2 with S = --stage-steps (448 = 14 epochs × 32: the recipe's pretrain stage).
* Validation (validate.rs:62-131, trainer.rs:436-478, 499-525): the stage's validation pairs are apr's: if the list
  has more than evaluation.max_pairs = 12, it is shuffled with the stream (seed, Validation, [stage])
  (rand's Fisher-Yates, reproduced here) and the first 12 are kept — a seeded random 12, not the
  first 12. Per pair, encoder in eval mode on each cloud alone, the pair augmented rigidly only
  (evaluation.augment = true → AugmentMode::RigidOnly: yaw and centring, no scale, no jitter) from
  the stream (seed, Validation, [stage, k, 0]); 5000 voxels per cloud without replacement (seeds from
  the stream [stage, k, 1]); nearest target feature (‖c‖² − 2q·c, f32) per sampled source voxel; hit
  when the representative points lie < 0.3 m apart after M; hit ratio per pair; feature-match recall
  = fraction of pairs with hit ratio > 0.05. At step 0 and every --eval-every steps (32 = one apr
  epoch) and after the last step.

Random draws: with `--rng rust` (default) every draw apr's trainer makes from its ChaCha8 streams
(rng.rs:28-47: derive(seed, purpose, indices) → ChaCha8Rng::seed_from_u64) is reproduced bit for bit by a
port of rand_chacha 0.10 / rand 0.10.5 (seed_from_u64's PCG32 fill, ChaCha8 blocks, f64 = (u64 >> 11)
·2⁻⁵³, Canon's and Lemire's integer ranges, SliceRandom::shuffle with IncreasingUniform,
seq::index::sample's floyd/inplace/rejection choice, apr_cloud::random_indices): the epoch orders,
the yaw angles and scales, the loss's candidate and positive draws, the validation pairs, their
rotations and sampled voxels are apr's. Not reproduced: the jitter values (apr draws them with
rand_distr's ziggurat; here numpy, seeded by the same stream key: the jitter coins are apr's up to
the first jittered cloud, the rest is numpy's) and BLAS/float summation orders. So with the same initial weights the
two runs see the same pairs, the same augmented voxels and the same samples; the curves differ by
float rounding, the jitter noise and the engines. `--rng numpy` draws the training order,
augmentation and loss samples, and the validation rotations and sampled voxels, from numpy
Generators seeded by the same keys instead (the validation pairs stay apr's 12).

Output: one JSON line per validation ({"type": "validation", "step", "wall_s" (since the start),
"elapsed_s", "mean_hit_ratio", "feature_match_recall", "num_pairs", "hit_ratios"}) and per training
step ({"type": "step", "step" (steps completed, this one included = apr's global_step), "loss",
"lr", "step_s", and the loss parts, counts, grad_norm, timing}) to --out, flushed after every line.
FCGF only (L = hardest-contrastive, no decoder); the APR(a) variant would need apr's APCs.
"""
import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

# --- the recipe (configs/fcgf-synth.toml; every other key at ExperimentConfig's default) -------------
CHANNELS = (16, 32, 64, 128)
TR_CHANNELS = (32, 32, 32, 64)
OUT_CHANNELS = 32
BN_MOMENTUM = 0.05
NORMALIZE_EPS = 1e-12
VOXEL = np.float32(0.3)                                    # data.voxel_size (f32 in apr)
MAX_RANGE = np.float32(40.0)                               # data.max_range [m]
POS_RADIUS = np.float32(1.5 * float(VOXEL))                # positive_radius_voxels · voxel_size
MIN_POSITIVE_PAIRS = 300
MAX_PAIRS_PER_EPOCH = 64
BATCH_SIZE = 2
ROT_HALF_RANGE = math.radians(30.0) / 2.0                  # rotation_range_deg = 30, vertical axis
SCALE_PROBABILITY, MIN_SCALE, MAX_SCALE = 0.95, 0.8, 1.2
JITTER_PROBABILITY, JITTER_STD = 0.95, 0.01
NUM_POS_PER_BATCH, NUM_HN_PER_BATCH = 1024, 256
POS_MARGIN, NEG_MARGIN, NEG_WEIGHT, PDIST_EPS = 0.1, 1.4, 1.0, 1e-7
LEARNING_RATE, MOMENTUM, WEIGHT_DECAY = 0.5, 0.8, 1e-4
WARMUP_STEPS, MIN_LEARNING_RATE = 32, 0.005
EVAL_NUM_POINTS, HIT_THRESHOLD, FMR_THRESHOLD, EVAL_MAX_PAIRS = 5000, 0.3, 0.05, 12
STAGE = 0                                                  # the pretrain stage's index in apr's streams
NN_BLOCK_ROWS = 500

# --- apr's random streams (crates/apr-train/src/rng.rs) and the rand 0.10 draws it uses --------------
M32 = 0xFFFFFFFF
M64 = (1 << 64) - 1
PURPOSE = {"init": 1, "shuffle": 2, "augment": 3, "loss": 4, "validation": 5}


def splitmix64(z):
    z = (z + 0x9E3779B97F4A7C15) & M64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M64
    return z ^ (z >> 31)


def derive(seed, purpose, indices=()):
    """apr_train::rng::derive: the 64-bit key of (seed, purpose, indices)."""
    h = splitmix64(seed ^ splitmix64(PURPOSE[purpose]))
    for i in indices:
        h = splitmix64(h ^ splitmix64((i + 0x632BE59BD9B4E019) & M64))
    return h


def fnv1a(s):
    h = 0xCBF29CE484222325
    for b in s.encode():
        h = ((h ^ b) * 0x100000001B3) & M64
    return h


def seed_words(state):
    """rand_core 0.10 SeedableRng::seed_from_u64: the 32-byte seed (8 LE words) from PCG32."""
    words = []
    for _ in range(8):
        state = (state * 0x5851F42D4C957F2D + 0xA17654E46FBE17F3) & M64
        x = (((state >> 18) ^ state) >> 27) & M32
        rot = state >> 59
        words.append(((x >> rot) | (x << ((32 - rot) & 31))) & M32)
    return words


_SIGMA = (0x61707865, 0x3320646E, 0x79622D32, 0x6B206574)


def chacha_blocks(key, first_block, num_blocks, double_rounds=4):
    """`num_blocks` ChaCha blocks (64-bit counter from `first_block`, nonce 0) as one word array, in
    stream order; 4 double rounds = ChaCha8 (rand_chacha guts.rs)."""
    ctr = np.arange(first_block, first_block + num_blocks, dtype=np.uint64)
    init = [np.full(num_blocks, c, np.uint32) for c in _SIGMA] + [np.full(num_blocks, k, np.uint32) for k in key]
    init += [(ctr & np.uint64(M32)).astype(np.uint32), (ctr >> np.uint64(32)).astype(np.uint32),
             np.zeros(num_blocks, np.uint32), np.zeros(num_blocks, np.uint32)]
    x = [a.copy() for a in init]

    def qr(a, b, c, d):
        for p, q, r, n in ((a, b, d, 16), (c, d, b, 12), (a, b, d, 8), (c, d, b, 7)):
            x[p] += x[q]
            v = x[r] ^ x[p]
            x[r] = (v << np.uint32(n)) | (v >> np.uint32(32 - n))

    for _ in range(double_rounds):
        qr(0, 4, 8, 12), qr(1, 5, 9, 13), qr(2, 6, 10, 14), qr(3, 7, 11, 15)
        qr(0, 5, 10, 15), qr(1, 6, 11, 12), qr(2, 7, 8, 13), qr(3, 4, 9, 14)
    return np.stack([x[i] + init[i] for i in range(16)], axis=1).reshape(-1)


def _bound_u32(m):
    """rand's calculate_bound_u32: (m·(m+1)·…, count) just below 2³²."""
    product, current = m, m + 1
    while product * current <= M32:
        product *= current
        current += 1
    return product, current - m


class Draws:
    """rand 0.10.5's draws over a source of u32 words (`u32()`), as apr calls them."""

    def u64(self):
        lo = self.u32()
        return (self.u32() << 32) | lo

    def f64(self):  # StandardUniform for f64
        return (self.u64() >> 11) * (1.0 / (1 << 53))

    def _canon(self, n):  # [0, n), 1 <= n <= 2^32: UniformInt<u32>::sample_single_inclusive (biased Canon)
        if n == 1 << 32:
            return self.u32()
        m = self.u32() * n
        result, lo = m >> 32, m & M32
        if lo > ((1 << 32) - n) & M32:
            if lo + ((self.u32() * n) >> 32) > M32:
                result += 1
        return result

    def range(self, low, high):  # random_range(low..high) for u32 / usize < 2^32
        assert low < high <= M32
        return low + self._canon(high - low)

    def range_inclusive(self, low, high):  # random_range(low..=high)
        return low + self._canon(high - low + 1)

    def _lemire(self, n):  # Uniform::new(0, n).sample for u32
        thresh = ((1 << 32) - n) % n
        while True:
            m = self.u32() * n
            if m & M32 >= thresh:
                return m >> 32

    def shuffle(self, items):
        """SliceRandom::shuffle (partial_shuffle over the whole slice with IncreasingUniform)."""
        if len(items) <= 1:
            return items
        n, chunk, remaining = 0, 0, 1  # IncreasingUniform::new(rng, 0)
        for i in range(len(items)):
            next_n = n + 1
            if remaining == 0:
                bound, count = _bound_u32(next_n)
                chunk = self._canon(bound)
                nxt = count - 1
            else:
                nxt = remaining - 1
            if nxt == 0:
                j = chunk
            else:
                j, chunk = chunk % next_n, chunk // next_n
            remaining, n = nxt, next_n
            items[i], items[j] = items[j], items[i]
        return items

    def index_sample(self, length, amount):
        """rand::seq::index::sample(rng, length, amount), in draw order."""
        assert amount <= length <= M32
        f32 = np.float32
        j = 1 if length >= 500_000 else 0
        if amount < 163:
            c = ((1.6, 8.0 / 45.0), (10.0, 70.0 / 9.0))
            m4 = f32(c[0][j]) * f32(amount)
            inplace = amount > 11 and f32(length) < (f32(c[1][j]) + m4) * f32(amount)
            if not inplace:  # floyd
                out = []
                for t_hi in range(length - amount, length):
                    t = self.range_inclusive(0, t_hi)
                    if t in out:
                        out[out.index(t)] = t_hi
                    out.append(t)
                return out
        else:
            inplace = f32(length) < f32((270.0, 330.0 / 9.0)[j]) * f32(amount)
            if not inplace:  # rejection
                seen, out = set(), []
                for _ in range(amount):
                    p = self._lemire(length)
                    while p in seen:
                        p = self._lemire(length)
                    seen.add(p)
                    out.append(p)
                return out
        idx = list(range(length))
        for i in range(amount):
            k = self.range(i, length)
            idx[i], idx[k] = idx[k], idx[i]
        return idx[:amount]

    def random_indices(self, population, num):
        """apr_cloud::random_indices(.., WithoutReplacement, ..) with this stream as its ChaCha8."""
        idx = list(range(population))
        for i in range(num):
            k = self.range(i, population)
            idx[i], idx[k] = idx[k], idx[i]
        return idx[:num]


class RustStream(Draws):
    """ChaCha8Rng::seed_from_u64(key): a BlockRng's output is the plain word sequence of the blocks
    (u64 = two consecutive words, low first, also across a refill), so blocks are made in batches."""

    def __init__(self, key, blocks_per_refill=16):
        self.key, self.block, self.buf, self.pos, self.n = seed_words(key), 0, [], 0, blocks_per_refill

    def u32(self):
        if self.pos >= len(self.buf):
            self.buf = chacha_blocks(self.key, self.block, self.n).tolist()
            self.block += self.n
            self.pos = 0
        self.pos += 1
        return self.buf[self.pos - 1]


class NumpyStream:
    """`--rng numpy`: the same calls from a numpy Generator seeded by the stream's key."""

    def __init__(self, key):
        self.g = np.random.default_rng(key)

    def u64(self):
        return int(self.g.integers(0, 1 << 63)) * 2 + int(self.g.integers(0, 2))

    def f64(self):
        return float(self.g.random())

    def shuffle(self, items):
        perm = self.g.permutation(len(items))
        items[:] = [items[i] for i in perm]
        return items

    def index_sample(self, length, amount):
        return self.g.choice(length, amount, replace=False).tolist()

    def random_indices(self, population, num):
        return self.g.choice(population, num, replace=False).tolist()


def seeded_uniform(key, n, lo, up):
    """apr_sparse::init::seeded_values for Init::Uniform: n f64 values lo + (up − lo)·u."""
    words = chacha_blocks(seed_words(key), 0, (2 * n + 15) // 16)[: 2 * n].astype(np.uint64)
    u = ((words[0::2] | (words[1::2] << np.uint64(32))) >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))
    return lo + (up - lo) * u


def self_test():
    """The port against rand_chacha 0.10's ChaCha20 vectors and rand 0.10.5's value-stability
    tests (which use rand_pcg's Pcg32, embedded here)."""
    def words(key, n_blocks):
        return [int(w) for w in chacha_blocks(key, 0, n_blocks, double_rounds=10)]
    assert words([0] * 8, 2)[:16] == [
        0xade0b876, 0x903df1a0, 0xe56a5d40, 0x28bd8653, 0xb819d2bd, 0x1aed8da0, 0xccef36a8, 0xc70d778b,
        0x7c5941da, 0x8d485751, 0x3fe02477, 0x374ad8b8, 0xf4b8436a, 0x1ca11815, 0x69b687c3, 0x8665eeb2]
    assert words([0] * 8, 2)[16:20] == [0xbee7079f, 0x7a385155, 0x7c97ba98, 0x0d082d73]
    assert words([0] * 7 + [1 << 24], 2)[16:20] == [0x2452eb3a, 0x9249f8ec, 0x8d829d9b, 0xddd4ceb1]
    w = words([0, 1, 2, 3, 4, 5, 6, 7], 17)
    assert [w[17 * i] for i in range(4)] == [0xf225c81a, 0x6ab1be57, 0x04d42951, 0x70858036]

    class Pcg32(Draws):
        def __init__(self, seed, stream=11634580027462260723):
            self.inc = ((stream << 1) | 1) & M64
            self.state = (seed + self.inc) & M64
            self._step()

        def _step(self):
            self.state = (self.state * 6364136223846793005 + self.inc) & M64

        def u32(self):
            s = self.state
            self._step()
            x, rot = (((s >> 18) ^ s) >> 27) & M32, s >> 59
            return ((x >> rot) | (x << ((32 - rot) & 31))) & M32

    r = Pcg32(0x6F44F5646C2A7334)
    assert [r.f64() for _ in range(3)] == [0.7346051961657583, 0.20298547462974248, 0.8166436635290655]
    assert Pcg32(414).shuffle(list(range(13))) == [5, 11, 0, 8, 7, 12, 6, 4, 9, 3, 1, 2, 10]
    for length, amount, want in ((10, 6, [0, 9, 5, 4, 6, 8]), (25, 10, [24, 20, 19, 9, 22, 16, 0, 14]),
                                 (300, 8, [30, 283, 243, 150, 218, 240, 1, 189]),
                                 (300, 80, [31, 289, 248, 154, 221, 243, 7, 192]),
                                 (300, 180, [31, 289, 248, 154, 221, 243, 7, 192]),
                                 (1_000_000, 8, [103717, 963485, 826422, 509101, 736394, 807035, 5327, 632573]),
                                 (1_000_000, 180, [103718, 963490, 826426, 509103, 736396, 807036, 5327, 632573])):
        assert Pcg32(410).index_sample(length, amount)[:8] == want, (length, amount)
    print("self-test passed: ChaCha20 vectors, f64, shuffle, index::sample (floyd, inplace, rejection)")


# --- data (numpy + scipy only) ------------------------------------------------------------------------
def read_pair_list(path):
    """apr-data PairList CSV: `#` comments, the header `sequence,t0,t1`, then frame ids."""
    pairs, header = [], False
    for no, line in enumerate(Path(path).read_text().splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        if not header:
            if s.replace(" ", "") != "sequence,t0,t1":
                raise ValueError(f"{path}:{no}: expected the header `sequence,t0,t1`, found `{s}`")
            header = True
            continue
        seq, t0, t1 = (x.strip() for x in s.split(","))
        pairs.append((seq, int(t0), int(t1)))
    if not header:
        raise ValueError(f"{path}: no header `sequence,t0,t1`")
    return pairs


def pose_from_rows(values):
    """apr_cloud::pose_from_rows: 12 numbers (3×4 row-major) → 4×4, rotation projected onto SO(3)."""
    m = np.asarray(values, dtype=np.float64).reshape(3, 4)
    u, _, vt = np.linalg.svd(m[:, :3])
    d = 1.0 if np.linalg.det(u @ vt) >= 0 else -1.0
    t = np.eye(4)
    t[:3, :3] = u @ np.diag([1.0, 1.0, d]) @ vt
    t[:3, 3] = m[:, 3]
    return t


def inverse(t):
    out = np.eye(4)
    out[:3, :3] = t[:3, :3].T
    out[:3, 3] = -t[:3, :3].T @ t[:3, 3]
    return out


def transform(points, t):
    """apr_cloud::transform_points: f32 points, f64 matrix, m00·x + m01·y + m02·z + m03 per row."""
    p = points.astype(np.float64)
    cols = [t[r, 0] * p[:, 0] + t[r, 1] * p[:, 1] + t[r, 2] * p[:, 2] + t[r, 3] for r in range(3)]
    return np.stack(cols, axis=1).astype(np.float32)


class Sequence:
    """A KITTI-layout sequence as apr-data opens it with pose_source = "semantic_kitti": frames by
    id (sorted `velodyne/NNNNNN.bin`), LiDAR poses Tr⁻¹·P(id)·Tr from `poses.txt` and `calib.txt`."""

    def __init__(self, folder, cache_size=96):
        self.dir = Path(folder)
        files = [p for p in (self.dir / "velodyne").iterdir() if p.suffix == ".bin" and p.stem.isdigit()]
        files.sort(key=lambda p: int(p.stem))
        self.ids = [int(p.stem) for p in files]
        self.files = files
        self.position = {i: k for k, i in enumerate(self.ids)}
        cam = [pose_from_rows(line.split()) for line in (self.dir / "poses.txt").read_text().splitlines()
               if line.strip()]
        tr = None
        for line in (self.dir / "calib.txt").read_text().splitlines():
            key, _, rest = line.partition(":")
            if key.strip() in ("Tr", "Tr_velo_to_cam"):
                tr = pose_from_rows(rest.split())
        if tr is None:
            raise ValueError(f"{self.dir / 'calib.txt'}: no `Tr`")
        tr_inv = inverse(tr)
        self.poses = [tr_inv @ cam[i] @ tr for i in self.ids]
        self.cache, self.cache_size = {}, cache_size

    def target_from_source(self, p0, p1):
        return inverse(self.poses[p1]) @ self.poses[p0]

    def cut_frame(self, position):
        """The frame's points (non-finite ones dropped, as apr_cloud::io::read), |p| < 40 m."""
        if position not in self.cache:
            raw = np.fromfile(self.files[position], dtype=np.float32).reshape(-1, 4)[:, :3]
            raw = raw[np.isfinite(raw).all(1)]
            keep = raw[:, 0] * raw[:, 0] + raw[:, 1] * raw[:, 1] + raw[:, 2] * raw[:, 2] < MAX_RANGE * MAX_RANGE
            if len(self.cache) >= self.cache_size:
                self.cache.pop(next(iter(self.cache)))
            self.cache[position] = np.ascontiguousarray(raw[keep])
        return self.cache[position]


class Dataset:
    def __init__(self, root):
        self.root, self.sequences = Path(root), {}

    def open(self, name):
        """`5` and `05` name the same folder (pair lists write integers)."""
        if name not in self.sequences:
            seq_dir = self.root / "sequences"
            hits = [d for d in sorted(seq_dir.iterdir()) if d.is_dir() and (
                d.name == name or (d.name.isdigit() and name.isdigit() and int(d.name) == int(name)))]
            if not hits:
                raise FileNotFoundError(f"no sequence {name} under {seq_dir}")
            self.sequences[name] = Sequence(hits[0])
        return self.sequences[name]

    def resolve(self, pairs):
        """(name, id0, id1) → (name, Sequence, position0, position1)."""
        out = []
        for name, i0, i1 in pairs:
            s = self.open(name)
            out.append((name, s, s.position[i0], s.position[i1]))
        return out


def voxelize(points):
    """apr_cloud::voxel::quantize: floor(p / v) in f32, first point per voxel, first-occurrence order."""
    c = np.floor(points / VOXEL).astype(np.int64)
    key = ((c[:, 0] + (1 << 20)) << 42) | ((c[:, 1] + (1 << 20)) << 21) | (c[:, 2] + (1 << 20))
    _, first = np.unique(key, return_index=True)
    first.sort()
    return c[first].astype(np.int32), points[first]


def positive_pairs(r0, r1, m, radius):
    """apr_decoder::positive_pairs: (i, j) with ‖M·r0_i − r1_j‖ ≤ radius (f32), i ascending, per i
    closest first, ties by j."""
    from scipy.spatial import cKDTree
    moved = transform(r0, m)
    if len(moved) == 0 or len(r1) == 0:
        return np.zeros((0, 2), np.int64)
    sdm = cKDTree(moved).sparse_distance_matrix(cKDTree(r1), float(radius) * (1 + 1e-5) + 1e-6,
                                                output_type="ndarray")
    i, j = sdm["i"].astype(np.int64), sdm["j"].astype(np.int64)
    d = moved[i] - r1[j]
    d2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]
    keep = d2 <= np.float32(radius) * np.float32(radius)
    i, j, d2 = i[keep], j[keep], d2[keep]
    order = np.lexsort((j, d2, i))
    return np.stack([i[order], j[order]], axis=1)


def yaw_pose(theta, points):
    """augment.rs draw_rigid with the vertical axis: R from the unit quaternion (cos θ/2, sin θ/2·z),
    t = −R·mean(points) (centring)."""
    w, k = math.cos(theta / 2.0), math.sin(theta / 2.0)
    t = np.eye(4)
    t[:3, :3] = [[w * w - k * k, -2.0 * w * k, 0.0], [2.0 * w * k, w * w - k * k, 0.0], [0.0, 0.0, w * w + k * k]]
    if len(points):
        t[:3, 3] = -(t[:3, :3] @ points.astype(np.float64).mean(0))
    return t


def draw_rigid(points, stream):
    for _ in range(3):  # the random axis is drawn even for the vertical one (augment.rs:152-156)
        stream.f64()
    u = stream.f64()
    return yaw_pose(2.0 * ROT_HALF_RANGE * (u - 0.5), points)


def prepare_sample(p0, p1, m, mode, stream=None, jitter_key=None):
    """data.rs prepare_sample (steps 1-6) on two cut key frames. mode: "train", "rigid" or "none"."""
    t0 = t1 = np.eye(4)
    scale = 1.0
    if mode != "none":
        t0, t1 = draw_rigid(p0, stream), draw_rigid(p1, stream)
        if mode == "train":
            coin, u = stream.f64(), stream.f64()
            scale = MIN_SCALE + (MAX_SCALE - MIN_SCALE) * u if coin < SCALE_PROBABILITY else 1.0
    m = t1 @ m @ inverse(t0)
    m[:3, 3] *= scale
    s = np.float32(scale)
    q0, q1 = transform(p0, t0), transform(p1, t1)
    if s != 1.0:
        q0, q1 = q0 * s, q1 * s
    c0, r0 = voxelize(q0)
    c1, r1 = voxelize(q1)
    radius = POS_RADIUS * s
    pos = positive_pairs(r0, r1, m, radius) if mode != "rigid" else None
    f0, f1 = np.ones(len(c0), np.float32), np.ones(len(c1), np.float32)
    if mode == "train":
        # augment.rs input_features: per cloud a coin, then N(0, σ²) per voxel (rand_distr's ziggurat in
        # apr: its values and the stream position after them are not reproduced, so numpy from here on).
        g = np.random.default_rng(jitter_key)
        coin0 = stream.f64()
        if coin0 < JITTER_PROBABILITY:
            f0 += (JITTER_STD * g.standard_normal(len(f0))).astype(np.float32)
            coin1 = float(g.random())
        else:
            coin1 = stream.f64()
        if coin1 < JITTER_PROBABILITY:
            f1 += (JITTER_STD * g.standard_normal(len(f1))).astype(np.float32)
    return dict(c0=c0, r0=r0, f0=f0, c1=c1, r1=r1, f1=f1, m=m, positives=pos, scale=scale)


def epoch_order(num_pairs, epoch, streams):
    """trainer.rs epoch_order: 0..N shuffled by the stream (Shuffle, [stage, epoch]), then the first 64."""
    order = streams("shuffle", [STAGE, epoch]).shuffle(list(range(num_pairs)))
    return order[:MAX_PAIRS_PER_EPOCH]


def select_validation_pairs(pairs, seed):
    """trainer.rs stage_pairs: more than evaluation.max_pairs ⇒ apr's shuffle, then the first 12."""
    pairs = list(pairs)
    if len(pairs) > EVAL_MAX_PAIRS:
        RustStream(derive(seed, "validation", [STAGE])).shuffle(pairs)
        pairs = pairs[:EVAL_MAX_PAIRS]
    return pairs


def learning_rate(i, stage_steps):
    """optim.rs learning_rate, cosine schedule, for the step with 0-based index i in the stage."""
    if i < WARMUP_STEPS:
        return LEARNING_RATE * (i + 1) / WARMUP_STEPS
    span = max(stage_steps - (WARMUP_STEPS + 1), 0)
    progress = 0.0 if span == 0 else min((i - WARMUP_STEPS) / span, 1.0)
    return MIN_LEARNING_RATE + (LEARNING_RATE - MIN_LEARNING_RATE) * 0.5 * (1.0 + math.cos(math.pi * progress))


def prepare_validation(val_pairs, streams):
    """The fixed validation samples: rigid augmentation and the sampled voxels of each pair."""
    out = []
    for k, (name, seq, a, b) in enumerate(val_pairs):
        s = prepare_sample(seq.cut_frame(a), seq.cut_frame(b), seq.target_from_source(a, b), "rigid",
                           streams("validation", [STAGE, k, 0]))
        rng = streams("validation", [STAGE, k, 1])
        seed0, seed1 = rng.u64(), rng.u64()
        n0, n1 = len(s["c0"]), len(s["c1"])
        mk = RustStream if isinstance(rng, RustStream) else NumpyStream
        s["sel0"] = np.asarray(mk(seed0).random_indices(n0, min(n0, EVAL_NUM_POINTS)), np.int64)
        s["sel1"] = np.asarray(mk(seed1).random_indices(n1, min(n1, EVAL_NUM_POINTS)), np.int64)
        s["pair"] = (name, seq.ids[a], seq.ids[b])
        out.append(s)
    return out


# --- the network and the loss (torch + MinkowskiEngine, imported on first use) ------------------------
def build_encoder(seed, init):
    import torch
    import MinkowskiEngine as ME
    import MinkowskiEngine.MinkowskiFunctional as MEF
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import peer_train_step as base

    class HalfResUNetBN2C(base.ResUNetBN2C):
        CH, TR = list(CHANNELS), list(TR_CHANNELS)

        def forward(self, x):  # apr-backbone Fcgf::forward (the stage ReLUs are identities)
            s1 = self.block1(self.norm1(self.conv1(x)))
            s2 = self.block2(self.norm2(self.conv2(s1)))
            s4 = self.block3(self.norm3(self.conv3(s2)))
            s8 = self.block4(self.norm4(self.conv4(s4)))
            out = self.block4_tr(self.norm4_tr(self.conv4_tr(s8)))
            out = self.block3_tr(self.norm3_tr(self.conv3_tr(ME.cat(out, s4))))
            out = self.block2_tr(self.norm2_tr(self.conv2_tr(ME.cat(out, s2))))
            out = self.final(MEF.relu(self.conv1_tr(ME.cat(out, s1)))).F
            return out / torch.sqrt(out.pow(2).sum(1, keepdim=True) + NORMALIZE_EPS)

    torch.manual_seed(seed)
    net = HalfResUNetBN2C(out_channels=OUT_CHANNELS, bn_momentum=BN_MOMENTUM)
    if init == "rust":
        key = derive(seed, "init")
        for mname, mod in net.named_modules():
            if isinstance(mod, ME.MinkowskiConvolutionTranspose):
                transposed = True
            elif isinstance(mod, ME.MinkowskiConvolution):
                transposed = False
            else:
                continue
            volume = mod.kernel.shape[0] if mod.kernel.dim() == 3 else 1
            b = 1.0 / math.sqrt((mod.out_channels if transposed else mod.in_channels) * volume)
            for pname in ("kernel", "bias"):
                p = getattr(mod, pname, None)
                if p is None:
                    continue
                v = seeded_uniform(key ^ fnv1a(f"encoder.{mname}.{pname}"), p.numel(), -b, b)
                with torch.no_grad():
                    p.copy_(torch.from_numpy(v.astype(np.float32).reshape(tuple(p.shape))))
    return net


def encode(net, coords, feats):
    """The encoder on a batch of clouds (batch index = list position); rows in input order."""
    import torch
    import MinkowskiEngine as ME
    x = ME.SparseTensor(torch.from_numpy(np.concatenate(feats))[:, None],
                        coordinates=ME.utils.batched_coordinates([torch.from_numpy(c) for c in coords]))
    f = net(x)
    inv = getattr(x, "inverse_mapping", None)
    return f if inv is None or len(inv) != len(f) else f[inv.long()]


def hardest_contrastive(f0, f1, positives, batch_size, stream):
    """apr_decoder::hardest_contrastive (contrastive.rs, module docs steps 1-8)."""
    import torch
    n0, n1 = len(f0), len(f1)
    num_pos, num_hn = NUM_POS_PER_BATCH * batch_size, NUM_HN_PER_BATCH * batch_size
    sel0 = np.asarray(stream.index_sample(n0, min(n0, num_hn)), np.int64)
    sel1 = np.asarray(stream.index_sample(n1, min(n1, num_hn)), np.int64)
    sampled = positives[np.asarray(stream.index_sample(len(positives), num_pos), np.int64)] \
        if len(positives) > num_pos else positives
    p0, p1 = torch.from_numpy(sampled[:, 0]), torch.from_numpy(sampled[:, 1])
    pf0, pf1 = f0[p0], f1[p1]
    with torch.no_grad():
        def argmin(q, c):
            q, c = q.double(), c.double()
            return torch.cat([((q[i:i + 256, None, :] - c[None]) ** 2).sum(2).argmin(1)
                              for i in range(0, len(q), 256)]).numpy()
        hn0 = sel1[argmin(pf0, f1[torch.from_numpy(sel1)])]
        hn1 = sel0[argmin(pf1, f0[torch.from_numpy(sel0)])]
    m = max(n0, n1)
    keys = positives[:, 0] + positives[:, 1] * m
    keep0 = ~np.isin(sampled[:, 0] + hn0 * m, keys)
    keep1 = ~np.isin(hn1 + sampled[:, 1] * m, keys)
    positive = torch.relu((pf0 - pf1).pow(2).sum(1) - POS_MARGIN).mean()

    def side(fa, ia, fb, ib):
        if len(ia) == 0:
            return torch.zeros((), dtype=fa.dtype)
        d = torch.sqrt((fa[torch.from_numpy(ia)] - fb[torch.from_numpy(ib)]).pow(2).sum(1) + PDIST_EPS)
        return torch.relu(NEG_MARGIN - d).pow(2).mean()

    negative = (side(f0, sampled[keep0, 0], f1, hn0[keep0]) + side(f1, sampled[keep1, 1], f0, hn1[keep1])) * 0.5
    return dict(total=positive + NEG_WEIGHT * negative, positive=positive, negative=negative,
                num_positive=len(sampled), num_negative=[int(keep0.sum()), int(keep1.sum())])


def validate(net, samples):
    """validate.rs hit_ratio per pair, then the summary."""
    import torch
    net.eval()
    hits = []
    with torch.no_grad():
        for s in samples:
            if len(s["c0"]) == 0 or len(s["c1"]) == 0:
                hits.append(0.0)
                continue
            f0 = encode(net, [s["c0"]], [s["f0"]])
            f1 = encode(net, [s["c1"]], [s["f1"]])
            q, c = f0[torch.from_numpy(s["sel0"])].float(), f1[torch.from_numpy(s["sel1"])].float()
            cn = c.pow(2).sum(1)[None, :]
            nn = torch.cat([(cn - q[i:i + NN_BLOCK_ROWS] @ c.T * 2.0).argmin(1)
                            for i in range(0, len(q), NN_BLOCK_ROWS)]).numpy()
            p = transform(s["r0"][s["sel0"]], s["m"])
            d = p - s["r1"][s["sel1"][nn]]
            d2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]
            hits.append(float((d2 < np.float32(HIT_THRESHOLD * HIT_THRESHOLD)).sum()) / len(q))
    net.train()
    n = len(hits)
    return dict(num_pairs=n, feature_match_recall=sum(h > FMR_THRESHOLD for h in hits) / n if n else 0.0,
                mean_hit_ratio=sum(hits) / n if n else 0.0, hit_ratios=hits)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", default="data/synth")
    ap.add_argument("--train-pairs")
    ap.add_argument("--val-pairs")
    ap.add_argument("--out", default="peer_train_loop.jsonl")
    ap.add_argument("--steps", type=int, default=448)
    ap.add_argument("--stage-steps", type=int, default=448)
    ap.add_argument("--eval-every", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rng", choices=("rust", "numpy"), default="rust")
    ap.add_argument("--init", choices=("rust", "torch"), default="rust")
    ap.add_argument("--self-test", action="store_true")
    args = ap.parse_args()
    if args.self_test:
        self_test()
        return
    if not args.train_pairs or not args.val_pairs:
        ap.error("--train-pairs and --val-pairs are required")
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import torch
    import MinkowskiEngine as ME
    torch.set_num_threads(args.threads)
    t_start = time.perf_counter()
    stream_cls = RustStream if args.rng == "rust" else NumpyStream

    def streams(purpose, indices):
        return stream_cls(derive(args.seed, purpose, indices))

    ds = Dataset(args.root)
    train = ds.resolve(read_pair_list(args.train_pairs))
    val_all = ds.resolve(read_pair_list(args.val_pairs))
    val = select_validation_pairs(val_all, args.seed)
    net = build_encoder(args.seed, args.init)
    net.train()
    opt = torch.optim.SGD(net.parameters(), lr=LEARNING_RATE, momentum=MOMENTUM, weight_decay=WEIGHT_DECAY)
    bn_stats = [b for mod in net.modules() if isinstance(mod, torch.nn.BatchNorm1d)
                for b in (mod.running_mean, mod.running_var, mod.num_batches_tracked)]
    per_epoch = min(MAX_PAIRS_PER_EPOCH, len(train))
    steps_per_epoch = -(-per_epoch // BATCH_SIZE)
    out = open(args.out, "w")

    def emit(rec):
        out.write(json.dumps(rec) + "\n")
        out.flush()

    num_params = sum(p.numel() for p in net.parameters())
    emit(dict(type="run", torch=torch.__version__, minkowski_engine=ME.__version__, threads=torch.get_num_threads(),
              rng=args.rng, init=args.init, seed=args.seed, num_parameters=num_params, num_train_pairs=len(train),
              num_val_pairs=len(val_all), val_pairs=[[n, s.ids[a], s.ids[b]] for n, s, a, b in val],
              steps=args.steps, stage_steps=args.stage_steps, steps_per_epoch=steps_per_epoch))
    print(f"{len(train)} training pairs ({steps_per_epoch} steps an epoch), {len(val)} of {len(val_all)} validation "
          f"pairs; half-width ResUNetBN2C, {num_params} parameters, init {args.init}, rng {args.rng}; torch "
          f"{torch.__version__}, MinkowskiEngine {ME.__version__}, {torch.get_num_threads()} threads", flush=True)
    val_samples = prepare_validation(val, streams)

    def run_validation(step):
        t = time.perf_counter()
        v = validate(net, val_samples)
        emit(dict(type="validation", step=step, wall_s=time.perf_counter() - t_start,
                  elapsed_s=time.perf_counter() - t, **v))
        print(f"step {step:4d}  validation: mean hit ratio {v['mean_hit_ratio']:.4f}  "
              f"FMR {v['feature_match_recall']:.3f}  ({v['num_pairs']} pairs)", flush=True)

    run_validation(0)
    order, order_epoch = None, None
    for g in range(args.steps):
        t = time.perf_counter()
        epoch, k = divmod(g, steps_per_epoch)
        if order_epoch != epoch:
            order, order_epoch = epoch_order(len(train), epoch, streams), epoch
        batch = order[k * BATCH_SIZE:(k + 1) * BATCH_SIZE]
        lr = learning_rate(g, args.stage_steps)
        samples, dropped = [], 0
        for i, pi in enumerate(batch):
            name, seq, a, b = train[pi]
            key = derive(args.seed, "augment", [STAGE, epoch, k * BATCH_SIZE + i])
            s = prepare_sample(seq.cut_frame(a), seq.cut_frame(b), seq.target_from_source(a, b), "train",
                               stream_cls(key), jitter_key=key)
            s["pair"] = [name, seq.ids[a], seq.ids[b]]
            if len(s["positives"]) >= MIN_POSITIVE_PAIRS:
                samples.append(s)
            else:
                dropped += 1
        timing = dict(data=time.perf_counter() - t)
        rec = dict(type="step", step=g + 1, epoch=epoch, step_in_epoch=k, lr=lr, loss=None,
                   pairs=[s["pair"] for s in samples], num_samples=len(samples), num_dropped=dropped,
                   skipped=None)
        if not samples:
            rec["skipped"] = "empty_batch"
        else:
            t = time.perf_counter()
            snapshot = [b.detach().clone() for b in bn_stats]
            f0 = encode(net, [s["c0"] for s in samples], [s["f0"] for s in samples])
            f1 = encode(net, [s["c1"] for s in samples], [s["f1"] for s in samples])
            off0 = np.cumsum([0] + [len(s["c0"]) for s in samples])
            off1 = np.cumsum([0] + [len(s["c1"]) for s in samples])
            pos = np.concatenate([s["positives"] + [off0[b], off1[b]] for b, s in enumerate(samples)])
            loss = hardest_contrastive(f0, f1, pos, len(samples), streams("loss", [STAGE, epoch, k]))
            timing["forward"] = time.perf_counter() - t
            value = float(loss["total"].detach())
            rec.update(loss=value, positive_loss=float(loss["positive"].detach()),
                       negative_loss=float(loss["negative"].detach()), num_positive=loss["num_positive"],
                       num_negative=loss["num_negative"], scales=[s["scale"] for s in samples])
            if not math.isfinite(value):
                rec["skipped"] = "non_finite_loss"
            else:
                t = time.perf_counter()
                opt.zero_grad()
                loss["total"].backward()
                grad_norm = math.sqrt(sum(float(p.grad.double().pow(2).sum()) for p in net.parameters()
                                          if p.grad is not None))
                timing["backward"] = time.perf_counter() - t
                rec["grad_norm"] = grad_norm
                if not math.isfinite(grad_norm):
                    rec["skipped"] = "non_finite_gradient"
                else:
                    t = time.perf_counter()
                    for group in opt.param_groups:
                        group["lr"] = lr
                    opt.step()
                    timing["optimiser"] = time.perf_counter() - t
            if rec["skipped"]:
                with torch.no_grad():
                    for b, v in zip(bn_stats, snapshot):
                        b.copy_(v)
        rec["timing"] = timing
        rec["step_s"] = sum(timing.values())
        emit(rec)
        print(f"step {g + 1:4d}  lr {lr:.5f}  loss {rec['loss'] if rec['loss'] is None else round(rec['loss'], 4)}"
              f"  {rec['step_s']:.2f} s" + (f"  skipped: {rec['skipped']}" if rec["skipped"] else "")
              + (f"  ({dropped} pair(s) dropped)" if dropped else ""), flush=True)
        if (g + 1) % args.eval_every == 0 or g + 1 == args.steps:
            run_validation(g + 1)
    out.close()


if __name__ == "__main__":
    main()
