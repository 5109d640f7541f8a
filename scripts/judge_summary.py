"""The summary of scripts/judge.sh's measurements: each measure per shuffle seed, its mean
and sd over the seeds, and with a second directory (the default's) the rules' test:
mean_C >= mean_R - 2 sqrt(s_R^2/n_R + s_C^2/n_C) (docs/measurements/amd-zen3-2026-12-25-s39-rules.md).

    python3 scripts/judge_summary.py OUT [BASE]
"""
import glob, json, math, os, re, statistics, sys


def auc(errors, th):
    """LoFTR's AUC of corner errors (None or NaN: a failure) up to th pixels."""
    e = sorted(math.inf if x is None or x != x else x for x in errors)
    xs, rec = [0.0] + e, [k / len(e) for k in range(len(e) + 1)]
    last = sum(1 for x in xs if x < th)
    x, y = xs[:last] + [th], rec[:last] + [rec[last - 1]]
    return sum((x[i] - x[i - 1]) * (y[i] + y[i - 1]) / 2 for i in range(1, len(x))) / th


def ma5(path):
    """MA@5 (the table's MA row, the fourth threshold) of a `sam eval` table."""
    for line in open(path):
        if line.startswith("MA "):
            return float(line.split()[4])
    raise ValueError(f"{path}: no MA row")


def seeds(out, pattern):
    """The shuffle seeds measured in out, by their files' names, in order."""
    found = (re.search(r"-s(\d+)\.", os.path.basename(f)) for f in glob.glob(f"{out}/{pattern}"))
    return sorted(int(m.group(1)) for m in found if m)


def measures(out):
    """Each measure's value per seed: {name: {seed: value}}."""
    m = {}
    for what in ["pose", "stereo"]:
        m[f"{what} MA@5"] = {s: ma5(f"{out}/{what}-s{s}.txt") for s in seeds(out, f"{what}-s*.txt")}
    for s in seeds(out, "hom-s*.json"):
        j = json.load(open(f"{out}/hom-s{s}.json"))
        pp = j["per_pair"]
        runs = range(len(pp[0]["errors"]))
        # evd-adam left out: its rescue by the prewarp succeeds or fails with the seed.
        a12 = statistics.mean(auc([p["errors"][r] for p in pp if p["name"] != "evd-adam"], 10.0) for r in runs)
        for k, v in [("MA@5", j["ma"]["5"]), ("MA_text@5", j["ma_text"]["5"]), ("AUC@10 12 pairs", a12), ("AUC@10 13 pairs", j["auc"]["10"])]:
            m.setdefault(f"homography {k}", {})[s] = v
    return m


def line(name, v):
    vals = list(v.values())
    sd = statistics.stdev(vals) if len(vals) > 1 else 0.0
    return f"{name}: " + " ".join(f"{x:.4f}" for x in vals) + f"  (seeds {min(v)}-{max(v)}) mean {statistics.mean(vals):.4f} sd {sd:.4f}"


out = sys.argv[1]
base = measures(sys.argv[2]) if len(sys.argv) > 2 else {}
for x in ["graf", "boat"]:
    f = f"{out}/self-{x}.json"
    if os.path.exists(f):
        m = json.load(open(f))
        kept = [p for p in m if p["mutual"]]
        near = [p for p in kept if math.dist(p["source"], p["target"]) <= 5]
        print(f"self {x}: {len(kept)} of {len(m)} kept, {len(near)} within 5 px")
for name, v in measures(out).items():
    if not v:
        continue
    print(line(name, v))
    r = base.get(name)
    if r and len(r) > 1 and len(v) > 1:
        (mr, sr), (mc, sc) = [(statistics.mean(x.values()), statistics.stdev(x.values())) for x in (r, v)]
        th = mr - 2 * math.sqrt(sr**2 / len(r) + sc**2 / len(v))
        print(f"  base: {line(name, r).split(': ', 1)[1]}; threshold {th:.4f}: " + ("passes" if mc >= th else "FAILS"))
for f in sorted(glob.glob(f"{out}/synth-*.txt")):
    text = open(f).read()
    hom = re.search(r"homography AUC @3: \S+\s+@5: \S+\s+@10: (\S+)", text)
    ref = re.search(r"^refined\s+\S+\s+\S+\s+\S+\s+(\S+)", text, re.M)
    print(f"{os.path.basename(f)}: refined MA@5 {ref.group(1) if ref else '-'}" + (f", homography AUC@10 {hom.group(1)}" if hom else ""))
