#!/usr/bin/env bash
# The push ablation at a GPU budget: every variant, 3 seeds, in about 10 minutes on one GPU.
#
#   scripts/gpu_ablation.sh [OUT] [more pcflow ablate options]      # default OUT: outputs/gpu_ablation
#   BUDGET=tiny scripts/gpu_ablation.sh /tmp/smoke                   # a CPU smoke test of the same path (~1 min)
#
# Writes OUT/results.md (the table), OUT/results.json, OUT/learning_curves.png and OUT/flow_vs_image.png.
# On CUDA, `pcflow train` trains in bf16 autocast and `pcflow eval` samples on the GPU. Finished runs are
# skipped, so re-running after an interruption continues where it stopped.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-outputs/gpu_ablation}
shift || true
pcflow=${PCFLOW:-.venv/bin/pcflow}
case "${BUDGET:-gpu}" in
  gpu)
    # 200 push episodes at 64x64 (140 train), 3000 steps x batch 32: ~12x the CPU table's samples per run
    args=(--task push --episodes 200 --image-size 64 --steps 3000 --batch-size 32 --lr 1e-3 --warmup-steps 200
          --eval-batch-size 40 --threads 0 --collect-workers 8
          --variants flowdreamer vanilla septrain gtflow minknet --seeds 0 1 2) ;;
  tiny)
    # the ray-cast tabletop (no simulator), tiny models: checks the script, not the science
    args=(--task raycast-tabletop --episodes 6 --episode-steps 4 --image-size 32 --size tiny --steps 2 --batch-size 2
          --warmup-steps 0 --window 3 --num-inference-steps 1 --eval-batch-size 4 --collect-workers 1
          --curve-points 1 --curve-transitions 2 --variants flowdreamer vanilla --seeds 0) ;;
  *) echo "BUDGET must be gpu or tiny, got ${BUDGET}" >&2; exit 2 ;;
esac
# the rows "..., static copied": frame t kept wherever the flow moves points by less than 10 mm; stage 1
# trained on its own 4-step rollouts too and reading the colours its flow carries (docs/world_model.md)
"$pcflow" ablate --out "$out" --data "$out/data" --copy-static-mm 10 --stage1-unroll 4 --carry-stage1-colors \
    "${args[@]}" "$@"
