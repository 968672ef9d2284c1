#!/usr/bin/env python3
"""The peer of `decoder.rs`'s Chamfer bench: scipy cKDTree Chamfer on 20k + 20k points sampled from
KITTI 00 frames 0 and 10 (each in its own frame), build + query in both directions, as the
peers' micro-benchmark script (bench_micro.py, docs/REFERENCES.md 'Peer benchmarks') times it.
Run it just before and after `cargo bench -p apr-decoder` so the ratio comes from one session:

    python3 -m venv /tmp/peervenv && /tmp/peervenv/bin/pip install numpy scipy
    /tmp/peervenv/bin/python crates/apr-decoder/benches/peer_chamfer.py
"""
import pathlib
import time

import numpy as np
from scipy.spatial import cKDTree

ROOT = pathlib.Path(__file__).resolve().parents[4] / "shared/data/kitti-00/sequences/00/velodyne"


def scan(frame):
    return np.fromfile(ROOT / f"{frame:06d}.bin", dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)


def main():
    rng = np.random.default_rng(0)
    a, b = scan(0), scan(10)
    A = a[rng.choice(len(a), 20000, replace=False)]
    B = b[rng.choice(len(b), 20000, replace=False)]

    def chamfer(workers):
        da, _ = cKDTree(B).query(A, k=1, workers=workers)
        db, _ = cKDTree(A).query(B, k=1, workers=workers)
        return (da ** 2).mean() + (db ** 2).mean()

    for workers in (1, 2):
        chamfer(workers)
        ts = []
        for _ in range(9):
            t = time.perf_counter()
            value = chamfer(workers)
            ts.append(time.perf_counter() - t)
        print(f"scipy cKDTree chamfer 20k x 20k (build+query, workers={workers}): "
              f"median {np.median(ts) * 1e3:.1f} ms  CD={value:.4f} m^2")


if __name__ == "__main__":
    main()
