"""A study's evaluation of some variants, copied into a new study's folder so that it evaluates only the rest.

    python studies/encoder_learning/copy_record_rows.py RECORD OUT RUNS_DIR VARIANT...

Copies RECORD/plan.json, the rows of RECORD/results.jsonl.gz of the VARIANTs and of the random policy into
OUT/results.jsonl, and their entries of RECORD/runs.json (the weights digests that ``evaluate`` checks) into
OUT/runs.json with each checkpoint path moved under RUNS_DIR. Episodes are seeded by (evaluation seed, context,
episode) alone, so the copied rows are what evaluating those runs again in OUT would write. Refuses an OUT that
already has results.
"""

import gzip
import json
import shutil
import sys
from pathlib import Path


def main(record: Path, out: Path, runs: Path, variants: list[str]) -> None:
    if (out / "results.jsonl").exists():
        raise SystemExit(f"{out / 'results.jsonl'} exists: this copies into a new study only")
    kept = set(variants) | {"random"}
    with gzip.open(record / "results.jsonl.gz", "rt") as lines:
        rows = [line for line in lines if json.loads(line)["variant"] in kept]
    missing = set(variants) - {json.loads(row)["variant"] for row in rows}
    if missing:
        raise SystemExit(f"{record}: no rows of {sorted(missing)}")
    identities = {}
    for key, entry in json.loads((record / "runs.json").read_text()).items():
        if key.split(" seed ")[0] in kept:
            name = Path(entry["path"]).parents[1].name
            identities[key] = {**entry, "path": str(runs / name / "checkpoints" / "state.pt")}
    out.mkdir(parents=True, exist_ok=True)
    shutil.copy(record / "plan.json", out / "plan.json")
    (out / "runs.json").write_text(json.dumps(identities, indent=2) + "\n")
    (out / "results.jsonl.partial").write_text("".join(rows))
    (out / "results.jsonl.partial").rename(out / "results.jsonl")
    print(f"kept {len(rows)} episodes and {len(identities)} run identities of {sorted(kept)}")


if __name__ == "__main__":
    if len(sys.argv) < 5:
        raise SystemExit(__doc__)
    main(Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3]), sys.argv[4:])
