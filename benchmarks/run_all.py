"""Run every benchmark and write one JSON of their measurements and headline ratios.

Run: `.venv/bin/python benchmarks/run_all.py [--out benchmarks/results.json]`.
Each script runs in its own process (fresh JAX, its own compiles) with `--json`; the
output holds each script's measurements (ratios included) under its name, with the
command and its wall time. Takes 3-4 min on a 2-core machine.
"""

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).parent
SCRIPTS = ("plant", "rls", "control", "tuning")


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default=str(HERE / "results.json"))
    parser.add_argument("--only", nargs="*", choices=SCRIPTS, default=list(SCRIPTS))
    args = parser.parse_args()
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.only:
            out = Path(tmp) / f"{name}.json"
            cmd = [sys.executable, str(HERE / f"{name}.py"), "--json", str(out)]
            print(f"== {name}: {' '.join(cmd[1:])}", flush=True)
            start = time.perf_counter()
            subprocess.run(cmd, check=True)
            results[name] = json.loads(out.read_text())
            results[name]["command"] = f"python benchmarks/{name}.py"
            results[name]["wall_s"] = round(time.perf_counter() - start, 1)
    results["machine"] = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "processor": platform.processor(),
    }
    Path(args.out).write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
