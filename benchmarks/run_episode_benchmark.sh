#!/usr/bin/env bash
# Regenerates the committed episode benchmark from scratch:
#   benchmarks/episodes_ithor_v1.json, benchmarks/reports/ithor_oracle/{results.jsonl, report.*}
# Needs only `./install.sh`: the iTHOR scenes ship with the package (the run uses the built-in scene set).
# RANKERS adds model rankers, e.g. RANKERS=oracle,semantic,nonhier,vlfm,random,nearest,llm,likelihood (needs ./install.sh local).
# oracle (the oracle reference) and random (the chance reference) always belong in the list: the report prints the
# headroom between them. The report itself: benchmarks/regenerate.sh ithor_oracle (its declared primary comparison).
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
benchmarks/regenerate.sh ithor_oracle
