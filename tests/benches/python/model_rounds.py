"""Alternating rounds of xslider's model benchmark and PyTorch's, each round's ratios at
PyTorch's best thread count, and their medians: the side-by-side protocol of docs/benchmarks.md
as one command.

    pip install torch
    cargo build --release --locked --bin xslider
    python tests/benches/python/model_rounds.py [--rounds 5] [--xslider target/release/xslider]

Each round runs `xslider bench model --warmup 2 --iters 10`, then `bench_model.py` beside this
file with 2 threads and with 1 (or `--threads`), one after another in the same minutes, so that
a round's ratio compares runs under the same load; single runs on a shared machine move by a
third within minutes, so read the medians. Prints one JSON line a round and a summary line.
Extra arguments after `--` go to both benches (`-- --train-batch 16`); set
`XSLIDER_CPU_KERNELS` and the PyTorch side's variables in the environment to hold both to a
level (docs/benchmarks.md).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
CASES = ("train", "infer")


def run_json(command: list[str]) -> dict:
    """The JSON a bench prints on standard output; its standard error is passed through."""
    done = subprocess.run(command, check=True, stdout=subprocess.PIPE, text=True)
    try:
        return json.loads(done.stdout)
    except json.JSONDecodeError as error:
        sys.exit(f"{' '.join(command)}: its output is not JSON ({error})")


def rates(report: dict) -> dict[str, float]:
    """Sequences per second of each case, from either bench's JSON."""
    cases = report.get("report", report)
    missing = [case for case in CASES if case not in cases]
    if missing:
        sys.exit(f"a bench's JSON has no case {', '.join(missing)}")
    return {case: float(cases[case]["seq_per_s"]) for case in CASES}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--xslider", default="target/release/xslider")
    parser.add_argument("--threads", type=int, nargs="+", default=[2, 1])
    parser.add_argument("extra", nargs="*", help="after --: passed to both benches")
    args = parser.parse_args()
    if args.rounds < 1:
        sys.exit("--rounds must be at least 1")
    if not os.access(args.xslider, os.X_OK):
        sys.exit(f"{args.xslider}: no such program (cargo build --release --locked --bin xslider)")
    ratios: dict[str, list[float]] = {case: [] for case in CASES}
    for round_ in range(1, args.rounds + 1):
        started = time.strftime("%H:%M:%S", time.gmtime())
        ours = run_json(
            [args.xslider, "bench", "model", "--warmup", "2", "--iters", "10", *args.extra]
        )
        xslider = rates(ours)
        torch = {
            threads: rates(
                run_json(
                    [
                        sys.executable,
                        os.path.join(HERE, "bench_model.py"),
                        "--threads",
                        str(threads),
                        *args.extra,
                    ]
                )
            )
            for threads in args.threads
        }
        line = {
            "round": round_,
            "started_utc": started,
            "cpu_kernels": ours.get("cpu_kernels"),
            "xslider": xslider,
            "pytorch": {str(threads): torch[threads] for threads in args.threads},
        }
        for case in CASES:
            best = max(torch[threads][case] for threads in args.threads)
            ratios[case].append(xslider[case] / best)
            line[f"{case}_ratio"] = round(ratios[case][-1], 3)
        print(json.dumps(line), flush=True)
    summary = {
        f"{case}_ratio": {
            "median": round(statistics.median(values), 3),
            "min": round(min(values), 3),
            "max": round(max(values), 3),
        }
        for case, values in ratios.items()
    }
    print(json.dumps({"rounds": args.rounds, **summary}))


if __name__ == "__main__":
    main()
