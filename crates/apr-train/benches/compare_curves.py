#!/usr/bin/env python3
"""apr's learning curve next to the reference stack's: reads apr's `metrics.jsonl` (written by `apr train`,
records with "type": "validation" carrying global_step, mean_hit_ratio, feature_match_recall) and the
.jsonl of `peer_train_loop.py` (records with "type": "validation" carrying step, …), and prints a Markdown
table of the validations at the steps both have, then the median step time of each (apr's: data +
forward + backward + optimiser of its step records in the same stage; the peer's: its step_s).
Standard library only:

    python3 crates/apr-train/benches/compare_curves.py models/fcgf-synth/metrics.jsonl \\
        $PEERS_ROOT/peer_fcgf_synth.jsonl [--stage pretrain] [--loss]

A step counts the optimiser steps completed, so apr's global_step 32 (after its first epoch) is the
peer's step 32. `--stage` picks apr's stage by name (default: pretrain, the stage the peer reproduces;
apr's global steps run on across stages). `--loss` adds the mean training loss over the steps before
each validation.
"""
import argparse
import json
import statistics


def read_jsonl(path):
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def mean(values):
    values = [v for v in values if v is not None]
    return sum(values) / len(values) if values else None


def fmt(v, digits=4):
    return "–" if v is None else f"{v:.{digits}f}"


def main():
    ap = argparse.ArgumentParser(description="apr vs peer validation curves as a Markdown table")
    ap.add_argument("apr_metrics", help="apr's metrics.jsonl (e.g. models/fcgf-synth/metrics.jsonl)")
    ap.add_argument("peer_metrics", help="the .jsonl written by peer_train_loop.py --out")
    ap.add_argument("--stage", default="pretrain", help="apr stage name (default: pretrain)")
    ap.add_argument("--loss", action="store_true", help="also the mean training loss before each validation")
    args = ap.parse_args()

    apr = [r for r in read_jsonl(args.apr_metrics) if r.get("stage") == args.stage]
    peer = read_jsonl(args.peer_metrics)
    apr_val = {r["global_step"]: r for r in apr if r.get("type") == "validation"}
    peer_val = {r["step"]: r for r in peer if r.get("type") == "validation"}
    apr_steps = [r for r in apr if r.get("type") == "step"]
    peer_steps = [r for r in peer if r.get("type") == "step"]
    common = sorted(set(apr_val) & set(peer_val))

    header = ["step", "apr mean hit ratio", "apr FMR", "peer mean hit ratio", "peer FMR"]
    if args.loss:
        header += ["apr mean loss", "peer mean loss"]
    print("| " + " | ".join(header) + " |")
    print("|" + " --- |" * len(header))
    prev = None
    for step in common:
        a, p = apr_val[step], peer_val[step]
        row = [str(step), fmt(a["mean_hit_ratio"]), fmt(a["feature_match_recall"], 3),
               fmt(p["mean_hit_ratio"]), fmt(p["feature_match_recall"], 3)]
        if args.loss:
            lo = -1 if prev is None else prev
            in_window = lambda s: lo < s <= step
            apr_loss = mean([(r.get("loss") or {}).get("total") for r in apr_steps if in_window(r["global_step"])])
            peer_loss = mean([r.get("loss") for r in peer_steps if in_window(r["step"])])
            row += [fmt(apr_loss), fmt(peer_loss)]
        prev = step
        print("| " + " | ".join(row) + " |")
    if not common:
        print(f"\n(no common validation steps: apr has {sorted(apr_val)[:5]}…, the peer {sorted(peer_val)[:5]}…)")

    apr_times = [sum(r["timing"].values()) for r in apr_steps if r.get("timing") and r.get("skipped") is None]
    peer_times = [r["step_s"] for r in peer_steps if r.get("step_s") is not None and r.get("skipped") is None]
    print()
    if apr_times:
        print(f"apr median step time: {statistics.median(apr_times):.3f} s over {len(apr_times)} steps "
              f"(data + forward + backward + optimiser)")
    if peer_times:
        run = next((r for r in peer if r.get("type") == "run"), {})
        engine = f" (torch {run['torch']}, MinkowskiEngine {run['minkowski_engine']}, {run['threads']} threads)" \
            if run else ""
        print(f"peer median step time: {statistics.median(peer_times):.3f} s over {len(peer_times)} steps{engine}")


if __name__ == "__main__":
    main()
