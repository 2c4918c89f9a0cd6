"""Run every benchmark script and write one combined JSON.

Run: ``python -m benchmarks.run --quick`` (CI sizes) or ``--full``. Each script in `SCRIPTS`
runs in its own process (``python -m benchmarks.<name> [--quick]``: its own compile cache
and peak-memory record); a missing script is noted, a failing one recorded with its exit
status and the tail of its output, and the others still run. The JSON files each script wrote
under ``results/`` are gathered into ``results/all-<quick|full>-<platform>.json`` with the
environment and the load average before and after each script.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import time

from benchmarks._common import RESULTS_DIR, environment
from jaxgrasp.records import versions, write_json

SCRIPTS = ("kinematics", "qp", "evaluate", "ga", "plan", "scaling")
OUTPUT_TAIL = 4000  # characters of a failed script's output kept in the record


def run_script(name: str, quick: bool) -> dict:
    """Run ``benchmarks.<name>`` in a subprocess; its exit status, time and result JSONs."""
    if importlib.util.find_spec(f"benchmarks.{name}") is None:
        return {"status": "missing"}
    command = [sys.executable, "-m", f"benchmarks.{name}"] + (["--quick"] if quick else [])
    before = time.time()
    load_before = os.getloadavg()[0]
    proc = subprocess.run(command, capture_output=True, text=True)
    record = {"status": "ok" if proc.returncode == 0 else "failed", "returncode": proc.returncode,
              "wall_s": time.time() - before, "loadavg_before": load_before,
              "loadavg_after": os.getloadavg()[0]}
    print(proc.stdout, end="")
    if proc.returncode != 0:
        record["output_tail"] = (proc.stdout + proc.stderr)[-OUTPUT_TAIL:]
        print(proc.stderr, end="", file=sys.stderr)
    record["results"] = {
        path.name: json.loads(path.read_text())
        for path in sorted(RESULTS_DIR.glob("*.json"))
        if path.stat().st_mtime >= before and not path.name.startswith("all-")
    }
    return record


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__)
    size = parser.add_mutually_exclusive_group(required=True)
    size.add_argument("--quick", action="store_true", help="CI sizes")
    size.add_argument("--full", action="store_true", help="every size (GPU)")
    parser.add_argument("--only", action="append", choices=SCRIPTS, help="run these scripts")
    args = parser.parse_args(argv)
    combined = {"quick": args.quick, "environment": environment(), "versions": versions(),
                "benchmarks": {}}
    for name in args.only or SCRIPTS:
        print(f"== benchmarks.{name}", flush=True)
        combined["benchmarks"][name] = record = run_script(name, args.quick)
        print(f"== {name}: {record['status']} ({record.get('wall_s', 0):.0f} s)", flush=True)
    env = combined["environment"]
    path = RESULTS_DIR / f"all-{'quick' if args.quick else 'full'}-{env['platform']}.json"
    write_json(path, combined)
    print(f"saved {path}")
    return combined


if __name__ == "__main__":
    main()
