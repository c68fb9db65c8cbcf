#!/usr/bin/env bash
# Regenerates the committed episode benchmark from scratch:
#   benchmarks/episodes_ithor_v1.json, benchmarks/reports/ithor_oracle/{results.jsonl, report.*}
# Needs only `./install.sh`: the iTHOR scenes ship with the package (the run uses the built-in scene set).
# RANKERS adds model rankers, e.g. RANKERS=oracle,semantic,nonhier,vlfm,random,nearest,llm,likelihood (needs ./install.sh local).
# oracle (upper bound) and random (lower bound) always belong in the list: the report prints the headroom between them.
set -euo pipefail
cd "$(dirname "$0")/.."
unset HSGON_ITHOR_SCENES
hsgon=.venv/bin/hsgon
out=benchmarks/reports/ithor_oracle
mkdir -p "$out"
$hsgon benchmark episodes --scenes hsgon_local/data/ithor_kitchens_bedrooms_v1.json.gz --out benchmarks/episodes_ithor_v1.json
rm -f "$out/results.jsonl" "$out/results.timing.jsonl"
start=$(date +%s)
$hsgon benchmark run --episodes benchmarks/episodes_ithor_v1.json --out "$out/results.jsonl" \
  --rankers "${RANKERS:-oracle,semantic,nonhier,vlfm,random,nearest}" --settings constrained,unconstrained --workers "${WORKERS:-2}"
echo "benchmark wall time: $(( $(date +%s) - start )) s (workers ${WORKERS:-2})"
$hsgon benchmark report "$out/results.jsonl" --out "$out" > /dev/null
echo "report: $out/report.md"
