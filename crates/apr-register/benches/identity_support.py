"""What supports the wrong estimates: reads DIR/apr_estimators.json (written by the example
`estimator_peers`) and, for every estimator, splits its failures at [5, 30] m (normal criterion)
into scoring failures (the wrong pose has more plain 0.6 m inliers than the ground truth: the
score preferred it) and search failures (the truth scores higher but was never proposed),
counts the identity-like ones (RRE < 3 deg, RTE within 3 m of the pair distance), and prints
the share of ground-to-ground correspondences in the support of the truth, of the identity and
of the wrong estimates.

    python3 crates/apr-register/benches/identity_support.py DIR
"""
import json
import os
import sys


def main():
    rows = json.load(open(os.path.join(sys.argv[1], "apr_estimators.json")))

    def ok(r):
        return "rre_deg" in r and r["rre_deg"] < 1.5 and r["rte_m"] < 0.6

    def share(sups):
        c = sum(s["count"] for s in sups)
        return 100.0 * sum(s["ground"] for s in sups) / c if c else float("nan")

    near = [r for r in rows if 5 <= r["distance_m"] <= 30]
    keys = [k for k in ("ransac", "ransac_ground", "graph_unweighted", "graph") if k in rows[0]]
    print(f"{len(near)} pairs at [5, 30] m; ground share of the support (plain count, 0.6 m): "
          f"truth {share([r['support_truth'] for r in near]):.0f} %, "
          f"identity {share([r['support_identity'] for r in near]):.0f} %")
    print("| estimator | registered | failures | scoring failures | search failures | "
          "identity-like | ground share of the wrong estimates' support |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for k in keys:
        fails = [r for r in near if not ok(r[k])]
        with_pose = [r for r in fails if "support" in r[k]]
        scoring = [r for r in with_pose if r[k]["support"]["count"] > r["support_truth"]["count"]]
        ident = [r for r in with_pose
                 if r[k]["rre_deg"] < 3 and abs(r[k]["rte_m"] - r["distance_m"]) < 3]
        print(f"| {k} | {len(near) - len(fails)}/{len(near)} | {len(fails)} | {len(scoring)} | "
              f"{len(with_pose) - len(scoring)} | {len(ident)} | "
              f"{share([r[k]['support'] for r in with_pose]):.0f} % |")


if __name__ == "__main__":
    main()
