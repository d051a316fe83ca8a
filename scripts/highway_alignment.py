"""Acceptance run of the batched highway-v0: step-exactness against highway-env and spawn statistics.

    python scripts/highway_alignment.py                       # all cells; resumes finished ones
    python scripts/highway_alignment.py --scenes 70 --out docs/results/highway_alignment.json
    python scripts/highway_alignment.py --report          # the markdown tables of a finished run
    python scripts/highway_alignment.py --normalize-reward --scenes 10 --float32-scenes 5 \
        --out docs/results/highway_alignment_normalized.json  # the same with reward.normalize on

For 8 and 20 vehicles, nominal and adversarial, and each ego action sequence (random, zero,
lane keeping), ``--scenes`` highway-env resets are copied into one BatchedHighwayEnv and both
are stepped for whole episodes (float64; float32 on a smaller set); then two-sample KS tests
compare ``--resets`` spawns of each simulator. Each finished cell is written to ``--out`` at
once, so an interrupted run continues where it stopped. ``--normalize-reward`` runs the
task with ``reward.normalize=True`` (the compared reward is then the normalised one) and
skips the spawn tests, which the reward does not touch.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import torch
from scipy.stats import ks_2samp

from torchrl_srpo.envs.highway.alignment import POLICIES, align_episodes, spawn_samples
from torchrl_srpo.envs.highway.config import HighwayConfig, HighwayRewardConfig

SETTINGS = [(8, False), (20, False), (8, True), (20, True)]


def _save(path: Path, results: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(results, indent=1, sort_keys=True))
    os.replace(tmp, path)


def markdown_report(results: dict) -> str:
    """Markdown tables of a results file: one row per cell, then the spawn KS p-values."""
    lines = [
        "| setting | ego actions | precision | scenes agreeing | steps | max state error | "
        "traffic lane changes (aborts) | traffic crashes | impacts |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    order = {f"{v} vehicles, {'adversarial' if a else 'nominal'}": i for i, (v, a) in enumerate(SETTINGS)}

    def rank(item):
        setting, policy, precision = item[0].rsplit(", ", 2)
        return order.get(setting, 99), precision != "float64", POLICIES.index(policy) if policy in POLICIES else 9

    for name, cell in sorted(results.get("cells", {}).items(), key=rank):
        setting, policy, precision = name.rsplit(", ", 2)
        state = max(v for k, v in cell["max_error"].items() if k.startswith("state_"))
        e = cell["events"]
        lines.append(
            f"| {setting} | {policy} | {precision} | {cell['agreeing']}/{cell['scenes']} | {cell['steps']} | "
            f"{state:.1e} | {e.get('lane_change_starts', 0)} ({e.get('lane_change_aborts', 0)}) | "
            f"{e.get('traffic_crashes', 0)} | {e.get('impacts', 0)} |"
        )
    cells = results.get("cells", {})
    total = sum(c["scenes"] for n, c in cells.items() if n.endswith("float64"))
    agree = sum(c["agreeing"] for n, c in cells.items() if n.endswith("float64"))
    lines.append(f"\nfloat64: {agree}/{total} scenes agree step by step ({100 * agree / max(total, 1):.1f} %).")
    spawn = results.get("spawn_ks", {})
    if spawn:
        names = list(next(iter(spawn.values())))
        lines += ["", "| spawn KS p-value | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
        for key, values in spawn.items():
            lines.append(f"| {key} | " + " | ".join(f"{values[n]:.3f}" for n in names) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=70, help="scenes per (setting, policy) cell, float64")
    parser.add_argument("--float32-scenes", type=int, default=30, help="scenes per setting, float32, lane keeping")
    parser.add_argument("--resets", type=int, default=2000, help="resets per simulator for the KS tests")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("docs/results/highway_alignment.json"))
    parser.add_argument("--report", action="store_true", help="print the tables of --out and exit")
    parser.add_argument("--normalize-reward", action="store_true",
                        help="the task with reward.normalize=True (no spawn tests)")
    args = parser.parse_args()
    if args.report:
        if not args.out.exists():
            parser.error(f"--report: {args.out} does not exist; run the alignment first")
        print(markdown_report(json.loads(args.out.read_text())))
        return
    for name in ("scenes", "float32_scenes", "resets"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    torch.set_num_threads(1)
    results = json.loads(args.out.read_text()) if args.out.exists() else {}
    results.setdefault("meta", {
        "command": "python scripts/highway_alignment.py " + " ".join(
            f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items()
            if k not in ("out", "report", "normalize_reward")) + (" --normalize-reward" if args.normalize_reward else ""),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores, torch {torch.__version__}",
    })
    cells = results.setdefault("cells", {})
    base = HighwayConfig(reward=HighwayRewardConfig(normalize=args.normalize_reward))
    for vehicles, adversarial in SETTINGS:
        setting = f"{vehicles} vehicles, {'adversarial' if adversarial else 'nominal'}"
        runs = [(policy, torch.float64, args.scenes) for policy in POLICIES] + [
            ("lane_keeping", torch.float32, args.float32_scenes)]
        for policy, dtype, scenes in runs:
            name = f"{setting}, {policy}, {str(dtype).removeprefix('torch.')}"
            if name in cells:
                print(f"{name}: done already ({cells[name]['agreeing']}/{cells[name]['scenes']})")
                continue
            start = time.perf_counter()
            float32 = dtype == torch.float32
            report = align_episodes(
                scenes=scenes, vehicles_count=vehicles, adversarial=adversarial, policy=policy,
                seed=args.seed + 1000 * len(cells), dtype=dtype, progress=True, config=base,
                rtol=1e-3 if float32 else None, atol=0.05 if float32 else None,
            )
            cells[name] = {
                "scenes": report.scenes, "agreeing": report.agreeing, "steps": report.steps,
                "max_error": report.max_error, "divergences": [list(map(str, d)) for d in report.divergences],
                "events": report.events, "seconds": time.perf_counter() - start,
                "tolerance": "rtol 1e-3, atol 0.05" if float32 else "rtol 1e-6, atol 1e-6",
            }
            _save(args.out, results)
            print(f"{name}: {report.agreeing}/{report.scenes} scenes agree over {report.steps} steps; "
                  f"events {report.events}")
    spawn = {} if args.normalize_reward else results.setdefault("spawn_ks", {})
    for vehicles in () if args.normalize_reward else (8, 20):
        key = f"{vehicles} vehicles"
        if key in spawn:
            continue
        config = HighwayConfig(vehicles_count=vehicles)
        ours = spawn_samples(args.resets, config, backend="batched", seed=args.seed)
        theirs = spawn_samples(args.resets, config, backend="highway_env", seed=args.seed)
        spawn[key] = {name: ks_2samp(ours[name], theirs[name]).pvalue for name in ours}
        _save(args.out, results)
        print(f"spawn KS p-values, {key}: " + ", ".join(f"{k} {v:.3f}" for k, v in spawn[key].items()))
    total = sum(c["scenes"] for n, c in cells.items() if n.endswith("float64"))
    agree = sum(c["agreeing"] for n, c in cells.items() if n.endswith("float64"))
    print(f"float64: {agree}/{total} scenes agree step by step ({100 * agree / max(total, 1):.1f} %)")


if __name__ == "__main__":
    main()
