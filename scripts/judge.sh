#!/bin/bash
# Measures a candidate matcher the way the rules since session 39 judge one against the
# default (docs/measurements/amd-zen3-2026-12-25-s39-rules.md): graf and boat matched with
# themselves, MegaDepth, stereo and the homography set (4 RANSAC runs) over query-shuffle
# seeds 0-11, then the held-out synthetic pairs; a summary with each measure's mean and sd
# over the seeds at the end, and with BASE (an earlier OUT of the default) the rules'
# two-standard-error test against it. Twelve seeds, not one: the seed that batches the
# queries moves the default's MegaDepth MA@5 over 0.886-0.914 and its homography 12-pair
# AUC@10 over 0.274-0.290.
#
#   scripts/judge.sh OUT SAM SYNTH_PROBE [HELD_OUT_PHOTOS [BASE]]
#
# SAM and SYNTH_PROBE: copies of target/release/sam and target/release/examples/synth_probe
# (copies, so that a rebuild cannot change them mid-run); extra `sam` flags go in ${SAM_FLAGS:-}
# (`--retry 2 --spec F`, say), a weights file and spec for the synthetic part in
# ${SYNTH_WEIGHTS:-} (`models/sam-tiny.safetensors F`), and its switches as synth_probe's own
# environment (SYNTH_RETRY=2 ...); ${SEEDS:-0 1 ... 11} chooses the seeds. Run from the
# repository root, ../shared/data beside it; without HELD_OUT_PHOTOS
# (scripts/fetch-held-out.sh) the synthetic part is skipped. Resumable: a measurement whose
# output exists is not run again (a stopped one leaves only a .tmp).
set -euo pipefail
out=$1 sam=$2 synth=$3 held=${4:-} base=${5:-}
data=../shared/data
seeds=${SEEDS:-0 1 2 3 4 5 6 7 8 9 10 11}
mkdir -p "$out"
# Runs "$@" into $1 unless $1 exists; the output appears only once complete.
run() { local f=$1; shift; [ -s "$f" ] && return 0; "$@" > "$f.tmp" 2>&1; mv "$f.tmp" "$f"; }
for x in graf boat; do
    [ -s "$out/self-$x.json" ] || "$sam" match data/homography/$x/1.png data/homography/$x/1.png --grid 8 --mnn ${SAM_FLAGS:-} --out "$out/self-$x.json" > "$out/self-$x.txt" 2>&1
done
for s in $seeds; do
    if [ ! -s "$out/hom-s$s.json" ]; then
        "$sam" eval homography $data/homography --ransac-runs 4 --shuffle-seed $s --json "$out/hom-s$s.json.tmp" ${SAM_FLAGS:-} > "$out/hom-s$s.txt"
        mv "$out/hom-s$s.json.tmp" "$out/hom-s$s.json"
    fi
done
for s in $seeds; do
    run "$out/pose-s$s.txt" "$sam" eval pose $data/pose/megadepth-sample --shuffle-seed $s ${SAM_FLAGS:-}
    run "$out/stereo-s$s.txt" "$sam" eval stereo $data/stereo --shuffle-seed $s ${SAM_FLAGS:-}
done
if [ -n "$held" ]; then
    for w in 1 2; do
        SYNTH_PER_PAIR=1200 SYNTH_MUTUAL=1 SYNTH_HOMOGRAPHY=20 run "$out/synth-w$w.txt" "$synth" "$held" 40 $w 320x240 0 ${SYNTH_WEIGHTS:-}
    done
    SYNTH_MUTUAL=1 run "$out/synth-ma.txt" "$synth" "$held" 40 1 320x240 0 ${SYNTH_WEIGHTS:-}
fi
python3 "$(dirname "$0")/judge_summary.py" "$out" $base | tee "$out/summary.txt"
