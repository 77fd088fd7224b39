#!/usr/bin/env bash
# Validation of the prediction path on the shipped model's 11 validation objects:
# templates shaped like a user's bank (level 2, upper hemisphere, 36 in-plane angles) box-cropped
# as matcher.predict does, and 220 box-cropped scenes with any camera roll. Evaluates Sim* with
# the ablations (delta sweep) and with query rotations -5 / 0 / 5 deg.
#   bash benchmarks/predict_validation.sh [OUT]     (default out/predict_validation)
# 2 CPU cores: about 30 min (rendering 7 min, scenes 2 min, box crops 1 min, features 12 min).
# Measured 2026-12-15 (docs/prediction.md): Acc15 65.0 +- 3.2 % without rotations,
# 67.3 +- 3.2 % with them (12 queries gained, 7 lost).
set -euo pipefail
D=${1:-out/predict_validation}
VAL=1300,1301,1302,2950,2951,2952,2953,2954,2955,2956,2957  # posekit/datasets/training_objects.json
mkdir -p "$D"
[ -f "$D/t_l2_ip36.h5" ] || python scripts/render.py --models training:all --obj-ids $VAL \
  --size 224 --quiet --preset custom --level 2 --hemisphere upper --inplane-steps 36 \
  --out "$D/t_l2_ip36.h5"
[ -f "$D/q_bbox_roll.h5" ] || python scripts/render.py --models training:all --obj-ids $VAL \
  --size 224 --quiet --mode queries --num-queries 20 --scene-seed 4 \
  --set-query photo_pool=val --set-query crop=bbox --set-query inplane_max_deg=180 \
  --out "$D/q_bbox_roll.h5"
[ -f "$D/t_l2_ip36.bbox.h5" ] || python -m matcher.recrop "$D/t_l2_ip36.h5" \
  "$D/t_l2_ip36.bbox.h5" --size 224 --scale 1.0 --quiet
python -m matcher.index --checkpoint pretrained --bank "$D/t_l2_ip36.bbox.h5"
python -m matcher.eval --checkpoint pretrained --bank "$D/t_l2_ip36.bbox.h5" \
  --queries "$D/q_bbox_roll.h5" --out "$D/eval" --overwrite --figures 0 --ablations
python -m matcher.eval --checkpoint pretrained --bank "$D/t_l2_ip36.bbox.h5" \
  --queries "$D/q_bbox_roll.h5" --out "$D/eval_rotations" --overwrite --figures 0 \
  --query-rotations=-5,0,5
