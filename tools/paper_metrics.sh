#!/usr/bin/env bash
# The paper's single-profile figures, metrics/paper/*.json: the whole pipeline with
# simulate.profile=default (every trial in the default physics, as in the paper) run in a
# temporary clone of this repository's committed state; its metrics are copied here. The
# README's second Results block is `whyfail report --metrics metrics/paper --markdown`.
set -euo pipefail
root=$(git rev-parse --show-toplevel)
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
git clone -q "$root" "$tmp/w"
cd "$tmp/w"
sed -i 's/^  profile: family$/  profile: default/' params.yaml
grep -q '^  profile: default$' params.yaml || { echo "params.yaml: no 'simulate.profile: family' line to change" >&2; exit 2; }
DVC_NO_ANALYTICS=1 RERUN_ANALYTICS=0 MPLBACKEND=Agg dvc repro -q
mkdir -p "$root/metrics/paper"
# One file a task and stage (learn_, explain_, prevention_, sim2real_<task>.json): the
# folder's old files go, so none of an earlier layout or a removed task stays behind.
rm -f "$root"/metrics/paper/*.json
cp metrics/*.json "$root/metrics/paper/"
echo "metrics/paper/: $(ls metrics/*.json | wc -l) files from simulate.profile=default"
