#!/usr/bin/env bash
# Issue 49's twin fine-tuning runs on a CPU, in the background and across sessions: MambaGlue-ALIKED
# and its fair control (LightGlue-ALIKED) take turns of CHUNK minutes on one thread each, so both
# stay at about the same step and one core is left free. Run again in a new session: each run
# resumes from its checkpoint; a finished run (weights.pth) is skipped. CACHE_WORKERS processes
# build the ALIKED feature cache the two share, before the first step (default 1).
# RUNS (default ~/.cache/mambaglue-loc/runs) holds the runs and the cache outside the work tree,
# which a new session lays anew: a session handed the same machine finds them there.
#   nohup bash scripts/finetune_aliked.sh >> ~/.cache/mambaglue-loc/finetune_aliked.log 2>&1 &
set -euo pipefail
cd "$(dirname "$0")/.."
chunk=${CHUNK:-30}
threads=${THREADS:-1}
runs=${RUNS:-$HOME/.cache/mambaglue-loc/runs}
mkdir -p "$runs"
while true; do
  pending=0
  for preset in mambaglue lightglue; do
    out=$runs/${preset}_aliked_ft
    [ -f "$out/weights.pth" ] && continue
    pending=1
    python -m mambaglue_loc.train --conf "configs/train/${preset}_aliked_ft.yaml" --output "$out" \
      --resume --threads "$threads" --max_minutes "$chunk" \
      --set cache_workers="${CACHE_WORKERS:-1}" cache_dir="$runs/cache"
  done
  [ "$pending" -eq 0 ] && break
done
echo "both runs finished"
