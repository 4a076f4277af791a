#!/usr/bin/env bash
# Mirror a benchmark run's records into the repository, so that a run flown over several sessions survives the
# loss of its machine (the run itself, runs/gating, is not committed):
#   bash docs/results/gating/backup.sh [SRC] [DST]    # defaults: runs/gating docs/results/gating/records
# Copies the top-level run.json and each scenario's trials.jsonl, run.json and starts.json, and gzips the per-frame
# diagnosis of every trial that did not land (the report's failure causes come from them). To go on elsewhere:
#   mkdir -p runs && cp -r docs/results/gating/records runs/gating && gunzip -r runs/gating
#   bash docs/results/gating/run.sh    # its flights and gate file must be those of the run (gate.json as committed)
set -euo pipefail
src=${1:-runs/gating}
dst=${2:-docs/results/gating/records}
[ -f "$src/run.json" ] || { echo "backup.sh: $src/run.json: no benchmark run there" >&2; exit 2; }
mkdir -p "$dst/scenarios"
cp "$src/run.json" "$dst/run.json"
for d in "$src"/scenarios/*/; do
  [ -d "$d" ] || continue
  n=$(basename "$d")
  mkdir -p "$dst/scenarios/$n"
  for f in trials.jsonl run.json starts.json; do [ -f "$d/$f" ] && cp "$d/$f" "$dst/scenarios/$n/"; done
  [ -f "$d/trials.jsonl" ] || continue
  python3 - "$d" "$dst/scenarios/$n" <<'PY'
import gzip, json, pathlib, sys
src, dst = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
for line in (src / "trials.jsonl").read_text().splitlines():
    row = json.loads(line)
    if row.get("success"):
        continue
    name = f"{row['model'].replace(':', '-').replace('=', '-')}_{row['trial']}.json"
    f = src / "diagnosis" / name
    out = dst / "diagnosis" / (name + ".gz")
    if f.is_file() and not out.exists():
        out.parent.mkdir(exist_ok=True)
        out.write_bytes(gzip.compress(f.read_bytes(), mtime=0))
PY
done
echo "backup.sh: $src -> $dst ($(cat "$dst"/scenarios/*/trials.jsonl 2>/dev/null | wc -l) trial rows)"
