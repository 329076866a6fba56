"""Record `meter-edge eval` of the official NYU XXS checkpoint on ICL-NUIM living room 1.

Runs the two commands a user would type (from the repository root), without and with median
scaling, and writes eval_icl.json and eval_icl.md next to this script. About 15 s on 2 cores.

    python benchmarks/eval_icl.py              # runs both, writes eval_icl.json and eval_icl.md
    python benchmarks/eval_icl.py --no-write   # runs both, prints the table only
"""
import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
BASE = ["meter-edge", "eval", "--data", "../shared/data/rgbd/icl_livingroom1", "--format", "icl",
        "--variant", "xxs", "--weights", "../shared/weights/build_model_best_nyu_xxs"]
ROWS = (("rmse_m", "RMSE (m)"), ("rel", "REL"), ("delta1", "delta1"), ("delta2", "delta2"), ("delta3", "delta3"),
        ("rmse_log", "RMSE log"), ("log10", "log10"), ("sq_rel", "Sq REL"))


def run(args):
    cmd = [sys.executable, "-m", "meter_edge"] + args[1:] + ["--json"]
    out = subprocess.run(cmd, cwd=str(REPO), capture_output=True, text=True, check=True)
    report = json.loads(out.stdout)
    rows = report.pop("per_image")
    scales = [r["scale"] for r in rows if "scale" in r]
    if scales:
        report["mean_median_scale"] = sum(scales) / len(scales)
    return {"command": " ".join(shlex.quote(a) for a in args), **report}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--no-write", action="store_true", help="print the table; leave the recorded files alone")
    args = ap.parse_args()
    runs = [run(BASE), run(BASE + ["--median-scaling"])]
    if not args.no_write:
        (HERE / "eval_icl.json").write_text(json.dumps({"runs": runs}, indent=2) + "\n")
    p = runs[0]["protocol"]
    paper = runs[0]["paper"]
    lines = [
        "# `meter-edge eval`: official METER-XXS (NYU) on ICL-NUIM living room 1",
        "",
        "Data: `../shared/data/rgbd/icl_livingroom1`, all %d frames (every 5th of the 211 of ICL-NUIM "
        "\"living room 1\", Handa et al., CC BY 3.0; synthetic renders, 640x480, depth uint16 mm)." % p["images"],
        "Checkpoint: the authors' `build_model_best_nyu_xxs` (NYU card: 192x256 input, per-image standardized, "
        "output in cm).",
        "",
        "Protocol: each frame resized (INTER_AREA) to 192x256, prediction brought back to 480x640 (bilinear) "
        "in metres and clamped to [%g, %g] m; valid pixels have ground truth in (%g, %g] m; no crop; metrics "
        "per image, then the mean over images. *Median scaling*: each prediction multiplied by "
        "median(gt) / median(pred) over its valid pixels before clamping." % (p["min_m"], p["cap_m"], p["min_m"],
                                                                            p["cap_m"]),
        "",
        "Commands (from the repository root; produced by `python benchmarks/eval_icl.py`):",
        "",
    ]
    lines += ["    %s" % r["command"] for r in runs]
    lines += ["", "| metric | metric depth | median scaling | metric depth, pooled | median scaling, pooled "
              "| paper, NYU Depth v2 test |", "|---|---|---|---|---|---|"]
    for key, label in ROWS:
        ref = paper.get(key) if paper else None
        lines.append("| %s | %.3f | %.3f | %.3f | %.3f | %s |" % (
            label, runs[0]["mean"][key], runs[1]["mean"][key], runs[0]["pooled"][key], runs[1]["pooled"][key],
            "%.3f" % ref if ref is not None else ""))
    lines += [
        "",
        "*Pooled*: every valid pixel of every image in one set before the metrics, as DenseDepth's NYU "
        "evaluation does, instead of metrics per image and their mean (BTS, monodepth2); `eval` prints "
        "both. The paper does not say which it uses.",
        "",
        "Reading: without scaling the NYU model overestimates this synthetic scene about twofold (mean "
        "median-scaling factor %.2f), so REL and delta1 are poor; with median scaling the relative structure "
        "is good (delta1 %.3f). The paper's row is NYU Depth v2's own test set (654 images), a different "
        "domain: it is shown for scale, not as a like-for-like comparison." % (
            runs[1]["mean_median_scale"], runs[1]["mean"]["delta1"]),
        "",
        "The ONNX runtime (`--model` with the exported file) gives the same figures to 1e-4 "
        "(tests/test_eval.py checks it against eval_icl.json).",
        "",
    ]
    if not args.no_write:
        (HERE / "eval_icl.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
