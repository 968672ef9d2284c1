"""The PyTorch peer of `benches/kpconv.rs`: KPConv as Predator's `models/blocks.py::KPConv`
computes it (pure torch: gather the neighbours, influences from the offsets, `[M, K, H] x [M, H, C]`,
one product per kernel point, normalised by the positive-neighbour count), on the inputs the Rust
bench writes to `target/kpconv-bench/`. Prints the median forward and forward + backward times.

    cargo bench -p apr-sparse --bench kpconv            # writes the inputs, times the Rust side
    python crates/apr-sparse/benches/peers/kpconv_torch.py [--threads 2] [--runs 10]
"""

import argparse
import json
import pathlib
import statistics
import time

import numpy as np
import torch


def kpconv(q_pts, s_pts, inds, x, kernel_points, weights, extent):
    s_pts = torch.cat((s_pts, torch.zeros_like(s_pts[:1, :]) + 1e6), 0)
    neighbors = s_pts[inds, :] - q_pts.unsqueeze(1)
    differences = neighbors.unsqueeze(2) - kernel_points
    sq_distances = torch.sum(differences**2, dim=3)
    all_weights = torch.clamp(1 - torch.sqrt(sq_distances) / extent, min=0.0)
    all_weights = torch.transpose(all_weights, 1, 2)
    x = torch.cat((x, torch.zeros_like(x[:1, :])), 0)
    neighb_x = x[inds]
    weighted = torch.matmul(all_weights, neighb_x)
    kernel_outputs = torch.matmul(weighted.permute((1, 0, 2)), weights)
    out = torch.sum(kernel_outputs, dim=0)
    count = torch.sum(torch.gt(torch.sum(neighb_x, dim=-1), 0.0), dim=-1)
    count = torch.max(count, torch.ones_like(count))
    return out / count.unsqueeze(1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dir", default=str(pathlib.Path(__file__).resolve().parents[4] / "target/kpconv-bench"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=10)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    d = pathlib.Path(a.dir)
    meta = json.loads((d / "meta.json").read_text())
    n, h, c = meta["points"], meta["width"], meta["channels"]
    pts = torch.from_numpy(np.fromfile(d / "points.f32", dtype="<f4").reshape(n, 3).copy())
    kp = torch.from_numpy(np.fromfile(d / "kernel_points.f32", dtype="<f4").reshape(-1, 3).copy())
    inds = torch.from_numpy(np.fromfile(d / "neighbors.u32", dtype="<u4").astype(np.int64).reshape(n, h))
    g = torch.Generator().manual_seed(0)
    x = torch.randn(n, c, generator=g, requires_grad=True)
    w = (0.05 * torch.randn(kp.shape[0], c, c, generator=g)).requires_grad_(True)

    def timed(f):
        f()  # warm-up
        t = []
        for _ in range(a.runs):
            s = time.perf_counter()
            f()
            t.append(time.perf_counter() - s)
        return statistics.median(t)

    def fwd():
        with torch.no_grad():
            kpconv(pts, pts, inds, x, kp, w, meta["extent"])

    def fwd_bwd():
        x.grad = None
        w.grad = None
        kpconv(pts, pts, inds, x, kp, w, meta["extent"]).sum().backward()

    print(json.dumps({
        "torch": torch.__version__,
        "threads": a.threads,
        "points": n,
        "width": h,
        "channels": c,
        "forward_ms": 1e3 * timed(fwd),
        "forward_backward_ms": 1e3 * timed(fwd_bwd),
    }))


if __name__ == "__main__":
    main()
