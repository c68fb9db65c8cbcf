#!/usr/bin/env bash
# Rebuilds any committed report under benchmarks/reports/ by one command, from the table below.
#
#   benchmarks/regenerate.sh --list                 every committed report: its kind and its commands
#   benchmarks/regenerate.sh REPORT [--out DIR]     rebuild REPORT; an `episodes` report from its committed results
#                                                   (seconds; --out writes it elsewhere, to compare)
#   benchmarks/regenerate.sh --results REPORT       rerun what made its results first (minutes to hours), then the report
#   benchmarks/regenerate.sh --table                the table itself (TOML), for tests/bench/test_regenerate.py
#
# Kinds: `episodes`: tables of `hsgon benchmark report` over committed results files (the test checks that the
# committed tables equal what the report command prints from them); `measured`: a script's measurement, timings
# or counts, whose page carries its command and the machine's load (no two runs give the same wall times), remade
# by running `rerun`. Commands run from the repository root with the venv's bin first on PATH ($HSGON_VENV, default
# .venv); they name files relative to the repository, ../shared (or $HSGON_SHARED) and documented variables only.
# In `report`, $RESULTS is the entry's results files (a .gz one unpacked to a temporary folder under its own
# name), $OUT the report's folder (or --out).
#
# When you add a report, add its entry here (contract 4) and commit its results file beside it (gzip if > 1 MB).
set -euo pipefail
cd "$(dirname "$0")/.."

TABLE=$(cat <<'EOF'
[ithor_oracle]
kind = "episodes"
path = "benchmarks/reports/ithor_oracle"
results = ["benchmarks/reports/ithor_oracle/results.jsonl"]
rerun = "benchmarks/run_episode_benchmark.sh"
report = 'hsgon benchmark report $RESULTS --primary semantic:random:SR@1:unconstrained --out "$OUT" > /dev/null'

[ithor_llm]
kind = "episodes"
path = "benchmarks/reports/ithor_llm"
results = ["benchmarks/reports/ithor_llm/results.jsonl"]
rerun = """rm -f benchmarks/reports/ithor_llm/results.jsonl benchmarks/reports/ithor_llm/results.timing.jsonl
hsgon benchmark run --episodes benchmarks/episodes_ithor_v1.json --limit 40 --backend local \
  --rankers oracle,semantic,cooccurrence,lgx,random --settings constrained,unconstrained --workers 2 \
  --out benchmarks/reports/ithor_llm/results.jsonl"""
report = 'hsgon benchmark report $RESULTS --primary cooccurrence:semantic:SR@1:unconstrained --out "$OUT" > /dev/null'

[houses_oracle]
kind = "episodes"
path = "benchmarks/reports/houses_oracle"
results = ["benchmarks/reports/houses_oracle/results.jsonl.gz"]
rerun = """work=$(mktemp -d)
hsgon benchmark run --episodes benchmarks/episodes_houses_v1.json --scenes benchmarks/houses_v1.json.gz --map given \
  --limit 100 --workers 2 --out "$work/results.jsonl"
gzip -n -c "$work/results.jsonl" > benchmarks/reports/houses_oracle/results.jsonl.gz"""
report = 'hsgon benchmark report $RESULTS --primary semantic:random:SR@1:unconstrained --out "$OUT" > /dev/null'

[map_modes]
kind = "episodes"
path = "benchmarks/reports/map_modes"
results = ["benchmarks/reports/map_modes/given.jsonl.gz", "benchmarks/reports/map_modes/observed.jsonl.gz"]
rerun = """work=$(mktemp -d)
python benchmarks/map_modes.py given benchmarks/reports/ithor_oracle/results.jsonl --limit 60 \
  --rankers oracle,semantic,vlfm,random | gzip -n > benchmarks/reports/map_modes/given.jsonl.gz
hsgon benchmark run --episodes benchmarks/episodes_ithor_v1.json --limit 60 --rankers oracle,semantic,vlfm,random \
  --settings constrained,unconstrained --map observed --workers 2 --out "$work/observed.jsonl"
gzip -n -c "$work/observed.jsonl" > benchmarks/reports/map_modes/observed.jsonl.gz"""
report = """hsgon benchmark report $RESULTS --primary 'HSG-ON-semantic [config 9312a1a8]:HSG-ON-semantic [config 39627412]:SR:unconstrained' \
  --out "$OUT" > /dev/null
python benchmarks/map_modes.py compare $RESULTS > "$OUT/compare.md\""""

[local_ranker_rooms]
kind = "episodes"
path = "benchmarks/reports/local_ranker/kitchens_bedrooms"
also = ["benchmarks/reports/local_ranker/README.md"]
results = ["benchmarks/reports/local_ranker/kitchens_bedrooms/results.jsonl.gz"]
rerun = """rm -f benchmarks/reports/local_ranker/kitchens_bedrooms/results*
hsgon benchmark run --episodes benchmarks/episodes_ithor_v1.json --backend local \
  --rankers oracle,semantic,cooccurrence,random --settings unconstrained --workers 1 \
  --out benchmarks/reports/local_ranker/kitchens_bedrooms/results.jsonl
gzip -n benchmarks/reports/local_ranker/kitchens_bedrooms/results.jsonl   # over 1 MB"""
report = 'hsgon benchmark report $RESULTS --primary cooccurrence:semantic:SR@1:unconstrained --out "$OUT" > /dev/null'

[local_ranker_held_out]
kind = "episodes"
path = "benchmarks/reports/local_ranker/livingrooms_bathrooms"
results = ["benchmarks/reports/local_ranker/livingrooms_bathrooms/results.jsonl"]
rerun = """rm -f benchmarks/reports/local_ranker/livingrooms_bathrooms/results*
hsgon benchmark episodes --scenes ithor_livingrooms_bathrooms_v1.json.gz --out benchmarks/episodes_livingrooms_bathrooms_v1.json
hsgon benchmark run --episodes benchmarks/episodes_livingrooms_bathrooms_v1.json --scenes ithor_livingrooms_bathrooms_v1.json.gz \
  --backend local --rankers oracle,semantic,cooccurrence,random --settings unconstrained --workers 1 \
  --out benchmarks/reports/local_ranker/livingrooms_bathrooms/results.jsonl"""
report = 'hsgon benchmark report $RESULTS --primary cooccurrence:semantic:SR@1:unconstrained --out "$OUT" > /dev/null'

[constrained_rule]
kind = "episodes"
path = "benchmarks/reports/constrained_rule"
results = ["benchmarks/reports/constrained_rule/path.jsonl.gz", "benchmarks/reports/constrained_rule/radius.jsonl.gz"]
rerun = """work=$(mktemp -d)
for rule in path radius; do
  hsgon benchmark run --episodes benchmarks/episodes_ithor_v1.json --rankers oracle,semantic,nonhier,vlfm,random,nearest \
    --settings constrained --constrained-rule $rule --workers 1 --out "$work/$rule.jsonl"
  gzip -n -c "$work/$rule.jsonl" > benchmarks/reports/constrained_rule/$rule.jsonl.gz
done"""
report = """hsgon benchmark report $RESULTS --out "$OUT" \
  --primary 'HSG-ON-semantic [radius rule]:HSG-ON-semantic [path rule]:SR:constrained' > /dev/null"""

[perception_noise]
kind = "measured"
path = "benchmarks/reports/perception_noise/report.md"
also = ["benchmarks/reports/perception_noise/report.json", "benchmarks/reports/perception_noise/report.png"]
rerun = "python benchmarks/perception_noise.py --rankers semantic,random --settings constrained --limit 60 --workers 2"

[llm_quality]
kind = "measured"
path = "benchmarks/reports/llm_quality.md"
rerun = """# HSGON_MODELS_DIR: your model folder, where the requantised copy goes (hsgon models quantize ... --type q4_0)
python benchmarks/llm_quality.py --decisions 100 --models smollm2 \
  --variants cooc,top3-cooc,fusion-cooc,lik-compact,top3-lik,fusion-lik,pmi-compact,top3-pmi,fusion-pmi,llm-compact
python benchmarks/llm_quality.py --decisions 100 --models gemma --variants cooc
python benchmarks/llm_quality.py --decisions 100 --models smollm2-135m-instruct-q4_1-requant-q4_0 --variants cooc
python benchmarks/llm_quality.py --decisions 100 --models smollm2 --variants llm-compact,cooc,cooc-seq"""

[llm_quality_held_out]
kind = "measured"
path = "benchmarks/reports/llm_quality_held_out.md"
results = ["benchmarks/reports/llm_quality_held_out.json.gz"]
rerun = """python benchmarks/llm_quality.py --held-out --models smollm2 --decisions 100 --threads 2 \
  --json benchmarks/reports/llm_quality_held_out.json.gz --out benchmarks/reports/llm_quality_held_out.md"""

[association]
kind = "measured"
path = "benchmarks/reports/association.md"
rerun = """python benchmarks/association.py --scenes ../shared/ithor/ithor_kitchens_bedrooms_v1.json.gz
# the image-encoder section: --image-encoder FOLDER (an OpenCLIP model folder); the `before` column: the same
# command in a checkout of 01442ee (git worktree add ../before 01442ee)"""

[support_namer]
kind = "measured"
path = "benchmarks/reports/support_namer.md"
rerun = "python benchmarks/support_namer.py --scenes ithor_kitchens_bedrooms_v1.json.gz"

[room_namer]
kind = "measured"
path = "benchmarks/reports/room_namer.md"
rerun = "python benchmarks/room_namer.py --out benchmarks/reports/room_namer.md"

[graph_scaling]
kind = "measured"
path = "benchmarks/reports/graph_scaling.md"
also = ["benchmarks/reports/graph_scaling.png"]
rerun = "python benchmarks/graph_scaling.py"

[perception_speed]
kind = "measured"
path = "benchmarks/reports/perception_speed.md"
rerun = """hsgon models quantize centernet-coco80 --type int8
python benchmarks/perception_speed.py --runs 20 --int8 centernet-coco80-int8"""

[int8_variants]
kind = "measured"
path = "benchmarks/reports/int8_variants.md"
rerun = "python benchmarks/int8_variants.py --runs 20"

[transformers_speed]
kind = "measured"
path = "benchmarks/reports/transformers_speed.md"
rerun = "python benchmarks/transformers_speed.py --runs 20 --threads 1 --budget 90"

[vlm_cost]
kind = "measured"
path = "benchmarks/reports/vlm_cost.md"
rerun = """nice python benchmarks/vlm_cost.py --llama-cpp-source DIR \
  --models smolvlm-256m-512,smolvlm-256m-512-overview,smolvlm-256m-512-compact
# Qwen2-VL-2B at its minimum (quoted in the page from an earlier run; ~25 min and 5 GB to build): --models qwen2vl-2b-min"""

[lvlm_queries]
kind = "measured"
path = "benchmarks/reports/lvlm_queries.md"
rerun = "python benchmarks/lvlm_queries.py"

[llm_latency]
kind = "measured"
path = "benchmarks/reports/llm_latency.md"
rerun = """hsgon models quantize smollm2-135m-instruct-q4_1 --type q4_0
python benchmarks/llm_latency.py --graphs 30 --threads 2 --models smollm2,smollm2-135m-instruct-q4_1-requant-q4_0 \
  --rankers cooc --builds portable=,avx512=$LLAMA512 --out benchmarks/reports/llm_latency.md --append
# $LLAMA512: a copy of the llama_cpp package built with `python -m hsgon_local.models.tools.cpu_features --cmake-args`"""

[latency]
kind = "measured"
path = "benchmarks/reports/latency"
rerun = """python benchmarks/reports/latency/make_reports.py --repeat 10
# cost.md alone (after the ithor_llm results change): python benchmarks/reports/latency/make_reports.py --skip-latency --skip-throughput"""

[latency_issue22]
kind = "measured"
path = "benchmarks/reports/latency/issue22"
rerun = """work=$(mktemp -d)
hsgon bench latency --backend local --ranker cooccurrence --components rank --cpus 2 --repeat 30 --out "$work" --name cooccurrence
hsgon bench latency --backend local --ranker llm --components rank --cpus 2 --repeat 30 --out "$work" --name llm
cp "$work"/cooccurrence.md "$work"/cooccurrence.json "$work"/llm.md "$work"/llm.json benchmarks/reports/latency/issue22/
# CPU seconds a decision (README.md's table; prints JSON):
taskset -c 0,1 python benchmarks/reports/latency/issue22/cpu_per_decision.py llm
taskset -c 0,1 python benchmarks/reports/latency/issue22/cpu_per_decision.py cooccurrence"""

[latency_quiet]
kind = "measured"
path = "benchmarks/reports/latency/quiet"
rerun = """work=$(mktemp -d)
hsgon bench latency --ranker cooccurrence --components rank --cpus 2 --repeat 30 --out "$work" --name cooccurrence
hsgon bench latency --ranker llm --components rank --cpus 2 --repeat 30 --out "$work" --name llm
cp "$work"/cooccurrence.* "$work"/llm.* benchmarks/reports/latency/quiet/"""

[benchmark_speed]
kind = "measured"
path = "benchmarks/reports/benchmark_speed.md"
rerun = """work=$(mktemp -d)
# first section: before = a checkout of cd8cb43 (git worktree add ../before cd8cb43); second section: before = 04bd643,
# after = 08a8cfa; each run from its own checkout (cd there), user CPU seconds and wall from /usr/bin/time, uptime around
for name in before after; do
  uptime; /usr/bin/time -v hsgon benchmark run --episodes benchmarks/episodes_ithor_v1.json --out "$work/run_$name.jsonl" \
    --rankers semantic,nonhier,random,nearest --settings constrained,unconstrained --workers 2; uptime
done
cmp "$work/run_before.jsonl" "$work/run_after.jsonl""""

[install_time]
kind = "measured"
path = "benchmarks/reports/install_time.md"
rerun = """t=$(mktemp -d); TIMEFORMAT="%R %U %S"
{ time { PIP_CACHE_DIR=$t/pipcache UV_CACHE_DIR=$t/uvcache HSGON_VENV=$t/venv ./install.sh demo >$t/log 2>&1; }; } 2>$t/time
# the `before` column: the same in a checkout of 50a0f0f (git worktree add ../before 50a0f0f)
# the unlocked test install and its newest-versions check (wall and CPU seconds printed):
# PIP_CACHE_DIR=$t/pipcache UV_CACHE_DIR=$t/uvcache tools/check-newest --keep test"""

[perception_models]
kind = "measured"
path = "benchmarks/reports/perception_models.md"
rerun = """work=$(mktemp -d)
export HSGON_ITHOR_SCENES=${HSGON_SHARED:-../shared}/ithor/ithor_kitchens_bedrooms_v1.json.gz
hsgon benchmark run --episodes benchmarks/episodes_ithor_v1.json --out "$work/models.jsonl" \
  --rankers semantic,random,oracle --settings constrained --constrained-rule path --limit 30 --perception models --workers 1
hsgon benchmark run --episodes benchmarks/episodes_ithor_v1.json --out "$work/oracle.jsonl" \
  --rankers semantic,random,oracle --settings constrained --constrained-rule path --limit 30 --perception oracle --workers 1
hsgon config show --perception models --toml | sed 's/fitted_surfaces = true/fitted_surfaces = false/' > "$work/nofit.toml"
hsgon benchmark run --episodes benchmarks/episodes_ithor_v1.json --out "$work/nofit.jsonl" \
  --rankers semantic --settings constrained --constrained-rule path --limit 30 --config "$work/nofit.toml" --workers 1
hsgon benchmark report "$work/models.jsonl" "$work/oracle.jsonl" --out "$work/report"
echo "results and report: $work\""""

[houses_v2_rooms]
kind = "episodes"
path = "benchmarks/reports/houses_v2_rooms"
results = ["benchmarks/reports/houses_v2_rooms/semantic_on.jsonl.gz",
           "benchmarks/reports/houses_v2_rooms/semantic_off.jsonl.gz",
           "benchmarks/reports/houses_v2_rooms/cooccurrence_on.jsonl.gz",
           "benchmarks/reports/houses_v2_rooms/cooccurrence_off.jsonl.gz"]
rerun = """work=$(mktemp -d)
# The committed files are prefixes of the episode file (README.md): semantic the first SEMANTIC_EPISODES, co-occurrence
# the first COOC_EPISODES; 330 each is the whole set. Unconstrained only: the house protocol's primary setting.
semantic=${SEMANTIC_EPISODES:-180}; cooc=${COOC_EPISODES:-60}
run() { hsgon benchmark run --episodes benchmarks/episodes_houses_v2.json --scenes benchmarks/houses_v2.json.gz \
  --settings unconstrained --workers 2 "$@"; }
run --rankers semantic,random --limit "$semantic" --out "$work/semantic_on.jsonl"            # room term at weight 1
run --rankers semantic --room-weight 0 --limit "$semantic" --out "$work/semantic_off.jsonl"  # no room term
run --rankers cooccurrence --room-prior on --limit "$cooc" --out "$work/cooccurrence_on.jsonl"
run --rankers cooccurrence --limit "$cooc" --out "$work/cooccurrence_off.jsonl"
for f in semantic_on semantic_off cooccurrence_on cooccurrence_off; do
  gzip -n -c "$work/$f.jsonl" > benchmarks/reports/houses_v2_rooms/$f.jsonl.gz
done"""
report = """hsgon benchmark report $RESULTS --out "$OUT" \
  --primary "HSG-ON-semantic [config f236fc9c]:HSG-ON-semantic [config a112ba5b]:SR:unconstrained" > /dev/null"""

[houses_v2]
kind = "episodes"
path = "benchmarks/reports/houses_v2"
results = ["benchmarks/reports/houses_v2/unconstrained.jsonl.gz", "benchmarks/reports/houses_v2/constrained.jsonl.gz"]
also = ["benchmarks/houses_v2.json.gz", "benchmarks/episodes_houses_v2.json"]
rerun = """work=$(mktemp -d)
hsgon scenes compose --rooms 3-4 --count 110 --seed 2025 --out benchmarks/houses_v2.json.gz \
  --scenes ithor_kitchens_bedrooms_v1.json.gz,ithor_livingrooms_bathrooms_v1.json.gz
hsgon benchmark episodes --kind house --starts doorway --seed 2025 --scenes benchmarks/houses_v2.json.gz \
  --out benchmarks/episodes_houses_v2.json
rankers=oracle,random,semantic,nonhier,nearest,vlfm
hsgon benchmark run --episodes benchmarks/episodes_houses_v2.json --scenes benchmarks/houses_v2.json.gz \
  --rankers $rankers --settings unconstrained --limit 200 --workers 2 --out "$work/unconstrained.jsonl"
hsgon benchmark run --episodes benchmarks/episodes_houses_v2.json --scenes benchmarks/houses_v2.json.gz \
  --rankers $rankers --settings constrained --constrained-rule radius --limit 60 --workers 2 --out "$work/constrained.jsonl"
for f in unconstrained constrained; do gzip -n -c "$work/$f.jsonl" > benchmarks/reports/houses_v2/$f.jsonl.gz; done"""
report = 'hsgon benchmark report $RESULTS --primary oracle:random:SR:unconstrained --out "$OUT" > /dev/null'

[houses_v2_seed2026]
kind = "episodes"
path = "benchmarks/reports/houses_v2_seed2026"
results = ["benchmarks/reports/houses_v2_seed2026/seed2026.jsonl.gz",
           "benchmarks/reports/houses_v2_seed2026/seed2026_constrained.jsonl.gz"]
also = ["benchmarks/houses_v2_2026.json.gz", "benchmarks/episodes_houses_v2_2026.json"]
rerun = """work=$(mktemp -d)
hsgon scenes compose --rooms 3-4 --count 40 --seed 2026 --out benchmarks/houses_v2_2026.json.gz \
  --scenes ithor_kitchens_bedrooms_v1.json.gz,ithor_livingrooms_bathrooms_v1.json.gz
hsgon benchmark episodes --kind house --starts doorway --seed 2026 --scenes benchmarks/houses_v2_2026.json.gz \
  --out benchmarks/episodes_houses_v2_2026.json
hsgon benchmark run --episodes benchmarks/episodes_houses_v2_2026.json --scenes benchmarks/houses_v2_2026.json.gz \
  --rankers oracle,random,semantic,nonhier,nearest,vlfm --settings unconstrained --limit 30 --workers 2 \
  --out "$work/seed2026.jsonl"
hsgon benchmark run --episodes benchmarks/episodes_houses_v2_2026.json --scenes benchmarks/houses_v2_2026.json.gz \
  --rankers oracle,random,semantic,nonhier,nearest,vlfm --settings constrained --constrained-rule radius --limit 30 \
  --workers 2 --out "$work/seed2026_constrained.jsonl"
for f in seed2026 seed2026_constrained; do gzip -n -c "$work/$f.jsonl" > benchmarks/reports/houses_v2_seed2026/$f.jsonl.gz; done"""
report = 'hsgon benchmark report $RESULTS --primary oracle:random:SR:unconstrained --out "$OUT" > /dev/null'

[room_layer]
kind = "measured"
path = "benchmarks/reports/room_layer.md"
rerun = """work=$(mktemp -d)
for w in 1 0; do
  hsgon benchmark run --episodes benchmarks/episodes_houses_v1.json --scenes benchmarks/houses_v1.json.gz \
    --map given --constrained-rule path --rankers semantic --workers 2 --room-weight $w --out "$work/houses_w$w.jsonl"
done
echo "results: $work (the paired figures: the snippet at the end of room_layer.md)\""""
EOF
)

venv_bin=$(realpath -m "${HSGON_VENV:-.venv}")/bin
export PATH="$venv_bin:$PATH"
export HSGON_SHARED=${HSGON_SHARED:-../shared}
python=$venv_bin/python

field() {  # field REPORT NAME: one field of an entry (lists joined by spaces), empty when absent
  TABLE="$TABLE" "$python" -c '
import os, sys, tomllib
table = tomllib.loads(os.environ["TABLE"])
if sys.argv[1] not in table:
    known = ", ".join(table)
    print(f"regenerate.sh: no report {sys.argv[1]!r} in the table; known: {known}", file=sys.stderr)
    sys.exit(2)  # bad input, as the other refusals here
value = table[sys.argv[1]].get(sys.argv[2], "")
print(" ".join(value) if isinstance(value, list) else value)' "$1" "$2"
}

run_commands() {  # the commands of one field, as one bash script, failing on the first error
  bash -c "set -euo pipefail
$1"
}

case "${1:-}" in
  --table) printf '%s\n' "$TABLE"; exit 0 ;;
  --list)
    TABLE="$TABLE" "$python" -c '
import os, tomllib
for name, entry in tomllib.loads(os.environ["TABLE"]).items():
    kind, path = entry["kind"], entry["path"]
    print(f"{name}  ({kind}: {path})")
    for key in ("results", "rerun", "report"):
        if key in entry:
            value = " ".join(entry[key]) if isinstance(entry[key], list) else entry[key]
            print(f"  {key}:", value.replace("\n", "\n    "))
    print()'
    exit 0 ;;
  --results) rerun=1; shift ;;
  -h|--help) sed -n '2,9p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
  "") sed -n '2,9p' "$0" | sed 's/^# \{0,1\}//' >&2; exit 2 ;;  # no REPORT: the usage, as an error
  *) rerun=0 ;;
esac

report=${1:?"usage: benchmarks/regenerate.sh [--results] REPORT [--out DIR] (--list shows the reports)"}
shift
out=""
if [[ "${1:-}" == "--out" ]]; then
  [[ -n "${2:-}" ]] || { echo "regenerate.sh: --out needs a folder" >&2; exit 2; }
  out=$2; shift 2
  [[ ! -e "$out" || -d "$out" ]] || { echo "regenerate.sh: --out $out is not a folder" >&2; exit 2; }
fi
[[ $# -eq 0 ]] || { echo "regenerate.sh: unexpected arguments: $*" >&2; exit 2; }
kind=$(field "$report" kind)

if [[ "$kind" != "episodes" ]]; then
  [[ -z "$out" ]] || { echo "regenerate.sh: --out is for episodes reports; $report ($kind) writes where its page says" >&2; exit 2; }
  echo "+ $report: $(field "$report" rerun)" >&2
  run_commands "$(field "$report" rerun)"
  exit 0
fi

if [[ $rerun == 1 ]]; then
  echo "+ $report results: $(field "$report" rerun)" >&2
  run_commands "$(field "$report" rerun)"
fi
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
RESULTS=""
for file in $(field "$report" results); do
  if [[ "$file" == *.gz ]]; then
    mkdir -p "$work/$(dirname "$file")"
    gunzip -c "$file" > "$work/${file%.gz}"
    timing=${file%.jsonl.gz}.timing.jsonl  # its wall times, kept plain beside it
    [[ ! -f "$timing" ]] || cp "$timing" "$work/$timing"
    file="$work/${file%.gz}"
  fi
  RESULTS="$RESULTS $file"
done
export RESULTS OUT=${out:-$(field "$report" path)}
mkdir -p "$OUT"
run_commands "$(field "$report" report)"
echo "$report: $OUT" >&2
