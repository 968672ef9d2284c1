"""TEASER++ beside apr-register's two global estimators, on exactly the same correspondences.

Run `cargo run --release -p apr-register --example estimator_peers -- DIR` first: it writes, for
every pair of DIR (the peers' layout of `apr eval --export-pairs DIR`), the mutual FPFH matches
as DIR/NAME/corr.bin (little-endian float32 rows `sx sy sz tx ty tz`) and apr's results as
DIR/apr_estimators.json. This script runs TEASER++ (teaserpp_python, built from source, see
docs/PERFORMANCE.md) on each corr.bin with the TEASER++ settings of the Open3D peer benchmark
(bench_o3d_reg.py, see docs/REFERENCES.md 'Peer benchmarks'): noise_bound 0.6 m, cbar2 1, no
scale, GNC-TLS rotation with factor 1.4, 100 iterations, cost threshold 1e-12, the default exact
max clique; no ICP. It prints the recall per distance bin (normal criterion: 1.5 deg, 0.6 m)
and the median time per pair of each estimator.

    python3 crates/apr-register/benches/peer_teaser.py DIR [--threads 2]
"""
import argparse
import json
import os
import statistics
import sys
import time

import numpy as np


def rre_rte(est, gt):
    r = est[:3, :3].T @ gt[:3, :3]
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos))), float(np.linalg.norm(est[:3, 3] - gt[:3, 3]))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dir")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import teaserpp_python as tp

    with open(os.path.join(args.dir, "apr_estimators.json")) as f:
        rows = json.load(f)
    for row in rows:
        folder = os.path.join(args.dir, row["pair"])
        corr = np.fromfile(os.path.join(folder, "corr.bin"), dtype="<f4").reshape(-1, 6)
        gt = np.loadtxt(os.path.join(folder, "gt.txt"))
        prm = tp.RobustRegistrationSolver.Params()
        prm.cbar2 = 1.0
        prm.noise_bound = 0.6
        prm.estimate_scaling = False
        prm.rotation_estimation_algorithm = tp.RotationEstimationAlgorithm.GNC_TLS
        prm.rotation_gnc_factor = 1.4
        prm.rotation_max_iterations = 100
        prm.rotation_cost_threshold = 1e-12
        src = np.ascontiguousarray(corr[:, :3].T.astype(np.float64))
        tgt = np.ascontiguousarray(corr[:, 3:].T.astype(np.float64))
        t0 = time.perf_counter()
        solver = tp.RobustRegistrationSolver(prm)
        solver.solve(src, tgt)
        sol = solver.getSolution()
        ms = (time.perf_counter() - t0) * 1e3
        est = np.eye(4)
        est[:3, :3] = sol.rotation
        est[:3, 3] = sol.translation
        rre, rte = rre_rte(est, gt)
        row["teaser"] = {"rre_deg": rre, "rte_m": rte, "ms": ms,
                         "max_clique": int(len(solver.getInlierMaxClique()))}
        print(f"{row['pair']} ({row['distance_m']:.1f} m, {row['correspondences']} corr, "
              f"{100 * row['truth_inlier_ratio']:.1f} % correct): "
              + "; ".join(f"{k} {row[k].get('rre_deg', float('nan')):.2f} deg "
                          f"{row[k].get('rte_m', float('nan')):.2f} m {row[k]['ms']:.0f} ms"
                          for k in ("graph", "graph_unweighted", "ransac", "ransac_ground", "teaser")
                          if k in row),
              file=sys.stderr)
    with open(os.path.join(args.dir, "estimators.json"), "w") as f:
        json.dump(rows, f, indent=1)

    bins = [(5, 10), (10, 20), (20, 30), (30, 40), (40, 50)]
    names = {"graph": "apr graph", "graph_unweighted": "apr graph, ground not weighed down",
             "ransac": "apr RANSAC (50k, conf. 0.999)",
             "ransac_ground": "apr RANSAC, ground weighed down", "teaser": "TEASER++"}
    names = {k: v for k, v in names.items() if k in rows[0]}

    def ok(r):
        return "rre_deg" in r and r["rre_deg"] < 1.5 and r["rte_m"] < 0.6

    used = [b for b in bins if any(b[0] <= r["distance_m"] <= b[1] for r in rows)]
    print("| estimator | " + " | ".join(f"[{a}, {b}] m" for a, b in used)
          + " | median ms/pair | median correspondences |")
    print("|---|" + "---:|" * (len(used) + 2))
    for k, label in names.items():
        cells = []
        for a, b in used:
            sel = [r for r in rows if a <= r["distance_m"] <= b]
            n = sum(ok(r[k]) for r in sel)
            cells.append(f"{n}/{len(sel)}")
        med = statistics.median(r[k]["ms"] for r in rows)
        corr = statistics.median(r["correspondences"] for r in rows)
        print(f"| {label} | " + " | ".join(cells) + f" | {med:.1f} | {corr:.0f} |")


if __name__ == "__main__":
    main()
