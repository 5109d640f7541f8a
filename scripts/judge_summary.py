"""The summary of scripts/judge.sh's measurements: what session 30's rule 4 compares."""
import glob, json, math, os, re, sys

out = sys.argv[1]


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


def mean(v):
    return sum(v) / len(v)


for x in ["graf", "boat"]:
    m = json.load(open(f"{out}/self-{x}.json"))
    kept = [p for p in m if p["mutual"]]
    near = [p for p in kept if math.dist(p["source"], p["target"]) <= 5]
    print(f"self {x}: {len(kept)} of {len(m)} kept, {len(near)} within 5 px")
for what in ["pose", "stereo"]:
    v = [ma5(f"{out}/{what}-s{s}.txt") for s in range(5)]
    print(f"{what} MA@5 by shuffle seed: " + " ".join(f"{a:.3f}" for a in v) + f"  mean {mean(v):.4f}")
rows = []
for s in range(3):
    j = json.load(open(f"{out}/hom-s{s}.json"))
    pp = j["per_pair"]
    runs = range(len(pp[0]["errors"]))
    a12 = mean([auc([p["errors"][r] for p in pp if p["name"] != "evd-adam"], 10.0) for r in runs])
    rows.append((j["ma"]["5"], j["ma_text"]["5"], a12, j["auc"]["10"]))
    print(f"homography seed {s}: MA@5 %.4f MA_text@5 %.4f AUC@10 12 pairs %.4f (13: %.4f)" % rows[-1])
print("homography mean: MA@5 %.4f MA_text@5 %.4f AUC@10 12 pairs %.4f (13: %.4f)" % tuple(mean([r[k] for r in rows]) for k in range(4)))
for f in sorted(glob.glob(f"{out}/synth-*.txt")):
    text = open(f).read()
    hom = re.search(r"homography AUC @3: \S+\s+@5: \S+\s+@10: (\S+)", text)
    ref = re.search(r"^refined\s+\S+\s+\S+\s+\S+\s+(\S+)", text, re.M)
    print(f"{os.path.basename(f)}: refined MA@5 {ref.group(1) if ref else '-'}" + (f", homography AUC@10 {hom.group(1)}" if hom else ""))
