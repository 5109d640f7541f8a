#!/bin/bash
# Measures a candidate matcher the way session 30's rule 4 judges one against the default
# (docs/measurements/amd-zen3-2026-12-21-s30-rules.md): graf and boat matched with themselves,
# MegaDepth and stereo MA over query-shuffle seeds 0-4, the homography set over seeds 0-2
# (4 RANSAC runs each), then the held-out synthetic pairs; a summary with the means at the end.
# Means over seeds, not one seed: the seed that batches the queries moves the default's
# MegaDepth MA@5 over 0.886-0.914.
#
#   scripts/judge.sh OUT SAM SYNTH_PROBE [HELD_OUT_PHOTOS]
#
# SAM and SYNTH_PROBE: copies of target/release/sam and target/release/examples/synth_probe
# (copies, so that a rebuild cannot change them mid-run); extra `sam` flags go in ${SAM_FLAGS:-}
# (`--weights F`, say), and a weights file for the synthetic part in ${SYNTH_WEIGHTS:-}.
# Run from the repository root, ../shared/data beside it; without HELD_OUT_PHOTOS
# (scripts/fetch-held-out.sh) the synthetic part is skipped. 18 minutes on the two-core
# Zen 3 host of session 30, where it reproduced the default's numbers of rule 4.
set -euo pipefail
out=$1 sam=$2 synth=$3 held=${4:-}
data=../shared/data
mkdir -p "$out"
for x in graf boat; do
    "$sam" match data/homography/$x/1.png data/homography/$x/1.png --grid 8 --mnn ${SAM_FLAGS:-} --out "$out/self-$x.json" > "$out/self-$x.txt" 2>&1
done
for s in 0 1 2 3 4; do
    "$sam" eval pose $data/pose/megadepth-sample --shuffle-seed $s ${SAM_FLAGS:-} > "$out/pose-s$s.txt"
    "$sam" eval stereo $data/stereo --shuffle-seed $s ${SAM_FLAGS:-} > "$out/stereo-s$s.txt"
done
for s in 0 1 2; do
    "$sam" eval homography $data/homography --ransac-runs 4 --shuffle-seed $s --json "$out/hom-s$s.json" ${SAM_FLAGS:-} > "$out/hom-s$s.txt"
done
if [ -n "$held" ]; then
    for w in 1 2; do
        SYNTH_PER_PAIR=1200 SYNTH_MUTUAL=1 SYNTH_HOMOGRAPHY=20 "$synth" "$held" 40 $w 320x240 0 ${SYNTH_WEIGHTS:-} > "$out/synth-w$w.txt"
    done
    SYNTH_MUTUAL=1 "$synth" "$held" 40 1 320x240 0 ${SYNTH_WEIGHTS:-} > "$out/synth-ma.txt"
fi
python3 "$(dirname "$0")/judge_summary.py" "$out" | tee "$out/summary.txt"
