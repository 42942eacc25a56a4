#!/usr/bin/env bash
# One short prepared GPU run (about 5 minutes on an H100): the paper preset's feature time,
# training-step time, policy-call time, a short training without the feature cache and a
# batched evaluation, each as JSON in $OUT (default ./gpu_check).
# DINOv3 weights are the user's file: without MICROHOOK_DINOV3 the ViT-B/16 runs with
# seeded random weights, which times it the same (every JSON records weights_id).
#   tools/gpu_check.sh [OUT]      (run from the repository root, with microhook installed)
set -euo pipefail
out="${1:-${OUT:-gpu_check}}"
mkdir -p "$out"
py="${PYTHON:-python}"
cli=("$py" -m microhook.cli)
weights=()
if [[ -n "${MICROHOOK_DINOV3:-}" ]]; then weights=(--option "weights=$MICROHOOK_DINOV3"); fi
"$py" - >"$out/device.json" <<'PY'
import json, torch
print(json.dumps({"torch": torch.__version__, "cuda": torch.version.cuda,
                  "gpu": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
                  "bf16": torch.cuda.is_available() and torch.cuda.is_bf16_supported()}))
PY
cat "$out/device.json"
# 1. Paper backbone: DINOv3 ViT-B/16, stride 8, 384 px (47x47 tokens), bf16 and fp32.
for precision in bf16 fp32; do
  "${cli[@]}" bench features --json --repeats 20 --backbone dinov3_vitb16 "${weights[@]}" \
    --option batches=1,8,32 --option device=cuda --option precision="$precision" \
    --option max_seconds=30 >"$out/features_$precision.json"
done
# 2. Training step on cached features of the paper shapes (768 x 47 x 47), bf16 and fp32.
for precision in bf16 fp32; do
  "${cli[@]}" bench train --json --repeats 20 --option preset_name=paper \
    --option samples=200 --option device=cuda --option precision="$precision" \
    >"$out/train_step_$precision.json"
done
# 3. One closed-loop policy call (backbone + head, batch 1).
"${cli[@]}" bench policy --json --repeats 50 --option preset_name=paper --option device=cuda \
  >"$out/policy_call.json"
# 4. The paper path without the cache: 4 demonstrations, 1 epoch, the frozen ViT on every
#    step's frames (--no-feature-cache), then the learnable ResNet-18 row of Table II.
"${cli[@]}" collect --episodes 4 --out "$out/demos" >/dev/null
"${cli[@]}" train --preset paper --data "$out/demos" --out "$out/run_paper" --val-episodes 1 \
  --no-feature-cache --device cuda --set epochs=1 --set random_backbone=true
"${cli[@]}" train --preset paper --method microact3d --data "$out/demos" --out "$out/run_resnet" \
  --val-episodes 1 --device cuda --set epochs=1 --set random_backbone=true
cp "$out/run_paper/history.json" "$out/train_paper_history.json"
cp "$out/run_resnet/history.json" "$out/train_resnet_history.json"
# 5. Batched evaluation on the GPU (a throwaway cpu-preset policy, 16 rollouts).
"${cli[@]}" bench evaluate --json --option device=cuda --option rollouts=16 --option rounds=1 \
  --option workers=4 >"$out/evaluate.json"
rm -rf "$out/demos" "$out"/run_*/last "$out"/run_*/best
echo "gpu_check: results in $out"
