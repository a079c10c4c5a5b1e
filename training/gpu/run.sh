#!/usr/bin/env bash
# Issue 12's GPU run: the paper's lite recipe from scratch and the frozen-encoder recipe, each trained for a fixed
# wall-clock budget on one device, then exported and evaluated on the held-out frames of the pack
# (training/gpu/pack.sh). Writes the scene files, the evaluations and summary.json into OUT; prints the table.
#
#   bash training/gpu/run.sh PACK OUT
#
# Settings (environment): ASCORE_GPU_DEVICE (cuda), ASCORE_GPU_MINUTES (training minutes per recipe, 2: with the
# lite recipe's 480x640 targets (about 80 s, one CPU core), exports and evaluations the run is planned at about
# 8 minutes, inside the device's 10 minutes per command; not yet run on a GPU), ASCORE_GPU_ITERATIONS (a step count instead, for the tests),
# ASCORE_GPU_LITE_SIZE (HxW of the lite recipe, the paper's 480x640), ASCORE_GPU_BATCH (the paper's 8),
# ASCORE_GPU_DRAWS (bank entries per frame of the encoder recipe; the trainer's default when unset),
# ASCORE_GPU_WORKERS (data loader workers, 8: the warps are computed on the CPU).
set -euo pipefail
pack=$(cd "${1:?pack folder (training/gpu/pack.sh)}" && pwd)
out=${2:?output folder}
mkdir -p "$out"
out=$(cd "$out" && pwd)
repo=$(cd "$(dirname "$0")/../.." && pwd)
device=${ASCORE_GPU_DEVICE:-cuda}
size=${ASCORE_GPU_LITE_SIZE:-480x640}
height=${size%x*}
width=${size#*x}
python=${ASCORE_PYTHON:-python3}

if ! "$python" -c "import poselib" 2>/dev/null; then
  "$python" -m pip install -q --no-index --no-deps --no-compile --target "$out/site" "$pack"/wheels/*.whl
  export PYTHONPATH="$out/site"
fi
export PYTHONPATH="$repo/training/src${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
trainer=("$python" -m ascore_train.cli)
if [ -n "${ASCORE_GPU_ITERATIONS:-}" ]; then
  budget=(--iterations "$ASCORE_GPU_ITERATIONS")
else
  budget=(--minutes "${ASCORE_GPU_MINUTES:-2}")
fi
draws=()
[ -n "${ASCORE_GPU_DRAWS:-}" ] && draws=(--draws "$ASCORE_GPU_DRAWS")
mapping=$(cat "$pack/mapping.txt")
heldout=$(cat "$pack/heldout.txt")
"$python" - <<'PY' | tee "$out/device.txt"
import platform, torch
name = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no CUDA device"
print(f"torch {torch.__version__}, {name}, {platform.platform()}")
PY

stamp() { date +%s.%N; }
t0=$(stamp)
echo "== lite, from scratch: prepare ${width}x${height}, train ${budget[*]} on $device"
"${trainer[@]}" prepare --dataset "$pack/redkitchen" --frames "$mapping" --cache "$out/cache" \
  --height "$height" --width "$width"
t1=$(stamp)
"${trainer[@]}" train --cache "$out/cache/${height}x${width}" --out "$out/lite" --preset lite --device "$device" \
  --batch-size "${ASCORE_GPU_BATCH:-8}" --workers "${ASCORE_GPU_WORKERS:-8}" --checkpoint-every 0 "${budget[@]}"
t2=$(stamp)
"${trainer[@]}" export --checkpoint "$out/lite/checkpoint.pt" --out "$out/lite.onnx"
"${trainer[@]}" evaluate --model "$out/lite.onnx" --dataset "$pack/redkitchen" --frames "$heldout" \
  --json "$out/lite-eval.json"
t3=$(stamp)
echo "== frozen ALIKE-n + MLP head: map ${budget[*]} on $device"
"${trainer[@]}" map --method regression --dataset "$pack/redkitchen" --encoder "$pack/encoder/alike-n.pth" \
  --holdout "$heldout" --device "$device" --min-accuracy 0 "${draws[@]}" "${budget[@]}" \
  --json "$out/encoder-eval.json" --out "$out/encoder.onnx"
t4=$(stamp)

"$python" - "$out" "$t0" "$t1" "$t2" "$t3" "$t4" <<'PY'
import json, sys
from pathlib import Path
out, (t0, t1, t2, t3, t4) = Path(sys.argv[1]), map(float, sys.argv[2:])
rows = {}
for recipe, seconds in (("lite", {"prepare_s": t1 - t0, "train_s": t2 - t1, "export_evaluate_s": t3 - t2}),
                        ("encoder", {"map_s": t4 - t3})):
    report = json.loads((out / f"{recipe}-eval.json").read_text())
    summary = report["summary"]
    rows[recipe] = {**{k: round(v, 1) for k, v in seconds.items()}, **{k: summary[k] for k in (
        "frames", "median_translation_cm", "median_rotation_deg", "pct_5cm_5deg", "pct_2cm_2deg", "pct_10cm_5deg")}}
lite_log = [json.loads(line) for line in (out / "lite" / "train_log.jsonl").read_text().splitlines()]
rows["lite"]["iterations"] = lite_log[-1]["iteration"] if lite_log else 0
(out / "summary.json").write_text(json.dumps(rows, indent=2) + "\n")
print("| recipe | held-out frames | median | 5cm/5deg | 2cm/2deg | 10cm/5deg | seconds |")
print("|---|---|---|---|---|---|---|")
for recipe, r in rows.items():
    median = f"{r['median_translation_cm']:.1f} cm / {r['median_rotation_deg']:.2f} deg"
    seconds = ", ".join(f"{k} {v}" for k, v in r.items() if k.endswith("_s"))
    print(f"| {recipe} | {r['frames']} | {median} | {r['pct_5cm_5deg']} % | {r['pct_2cm_2deg']} % | "
          f"{r['pct_10cm_5deg']} % | {seconds} |")
PY
