#!/usr/bin/env bash
# Render the out-of-family sets (posekit/datasets/unseen_objects.json) in both crop regimes:
#   A "aligned": 301 LINEMOD templates per object (no in-plane angles) against virtual-box
#     crops with no roll (the paper's protocol, as matcher.prepare's align_up gives);
#   B "box": level-2 upper-hemisphere templates x 36 in-plane angles, box-cropped as
#     matcher.predict does, against bounding-box crops of any camera roll.
# Scenes are hard: visibility down to 15 %, 1-4 occluders and 1-4 clutter objects that are the
# set's other objects (distractor_meshes), coloured lights, blur, noise and JPEG. Every stage is
# skipped when its file exists, so a rerun resumes. DIAGNOSE=1 also renders the diagnostic
# sets of the aligned regime: q_aligned_proc (the procedural, checkered distractors of the
# training scenes instead of the other objects) and q_plain (the training scenes' default
# settings: visibility >= 30 %, mild light and augmentations, procedural distractors).
# "family-val" renders the shipped model's in-family validation objects (the pretrained_split
# of posekit/datasets/training_objects.json) the same way, plus their original rolled scenes
# (q_rolled: virtual-box crops rolled by up to 15 deg, default scene settings), for the
# side-by-side table.
# Every scene set also comes as full frames (frames/, a BOP folder; see below).
#   bash benchmarks/unseen_render.sh val|test|family-val [OUT]   (default OUT: out/unseen)
# STAGES="frames t_l2_ip36" renders only those stages (what benchmarks/detection.py needs: the
# full frames and the in-plane templates); the names are the files' (t_lm, q_aligned, frames,
# q_frames_aligned, q_frames_box, q_box, t_l2_ip36, t_l2_ip36_bbox).
# Needs pybullet and `pip install --no-deps robosuite==1.5.2` (the meshes only).
set -euo pipefail
SET=${1:?usage: unseen_render.sh val|test|family-val [OUT]}
D=${2:-out/unseen}/$SET
if [ "$SET" = family-val ]; then
  FILE=posekit/datasets/training_objects.json; KEY=pretrained_split; PART=val; MODELS=training:all
else
  FILE=posekit/datasets/unseen_objects.json; KEY=split; PART=$SET; MODELS=training:$FILE
fi
IDS=$(python -c "import json,sys; print(','.join(map(str, json.load(open(sys.argv[1]))[sys.argv[2]][sys.argv[3]])))" "$FILE" "$KEY" "$PART")
MF=(--models "$MODELS" --obj-ids "$IDS" --quiet)  # full frames: no crop size
M=("${MF[@]}" --size 224)
# the validation scenes take the validation photo pool, the test scenes the test pool
POOL=$([ "$SET" = test ] && echo test || echo val)
SEED=$([ "$SET" = test ] && echo 3 || echo 2)
HARD=(--set-query photo_pool=$POOL --set-query min_visib=0.15 --set-query occluders=[1,4]
      --set-query clutter=[1,4] --set-query light_saturation_max=0.8
      --set-query light_energy_w=[60,700] --set-query purpose=test
      --set-query 'augment_params={"blur_max_px":2.5,"noise_max":12,"enhance":0.5,"jpeg_quality":[30,90]}')
CLUTTER=(--set-query distractor_meshes=true)
N=${NUM_QUERIES:-30}
mkdir -p "$D"
want() { [ -z "${STAGES:-}" ] || [[ " $STAGES " == *" $1 "* ]]; }
want t_lm && [ ! -f "$D/t_lm.h5" ] && python scripts/render.py "${M[@]}" --preset lm --resume --out "$D/t_lm.h5"
want q_aligned && [ ! -f "$D/q_aligned.h5" ] && python scripts/render.py "${M[@]}" --mode queries --num-queries "$N" \
  --scene-seed "$((SEED + 3))" "${HARD[@]}" "${CLUTTER[@]}" --set-query inplane_max_deg=0 --resume \
  --out "$D/q_aligned.h5"
# the same scenes as q_aligned (same seed), rendered whole by their source camera (640 x 480,
# LINEMOD K) into a BOP folder and cropped by matcher.prepare, as a user's photos are:
# q_frames_aligned (virtual box, up-aligned) and q_frames_box (the ground-truth box, any roll)
want frames && [ ! -f "$D/frames/test/done" ] && { python scripts/render.py "${MF[@]}" --mode queries --full-frame \
  --num-queries "$N" --scene-seed "$((SEED + 3))" "${HARD[@]}" "${CLUTTER[@]}" --resume \
  --out "$D/frames" && touch "$D/frames/test/done"; }
want q_frames_aligned && [ ! -f "$D/q_frames_aligned.h5" ] && python -m matcher.prepare --dataset bop --root "$D/frames" \
  --crop virtual --quiet --out "$D/q_frames_aligned.h5"
want q_frames_box && [ ! -f "$D/q_frames_box.h5" ] && python -m matcher.prepare --dataset bop --root "$D/frames" \
  --crop bbox --quiet --out "$D/q_frames_box.h5"
# WORKBENCH=1: the same frames by another renderer (Blender's Workbench: studio shading, none
# of the scene's lights), a renderer shift between the templates (Cycles) and the queries
if [ "${WORKBENCH:-0}" = 1 ]; then
  [ -f "$D/frames_wb/test/done" ] || { python scripts/render.py "${MF[@]}" --mode queries \
    --full-frame --engine workbench --num-queries "$N" --scene-seed "$((SEED + 3))" "${HARD[@]}" \
    "${CLUTTER[@]}" --resume --out "$D/frames_wb" && touch "$D/frames_wb/test/done"; }
  [ -f "$D/q_frames_wb_aligned.h5" ] || python -m matcher.prepare --dataset bop --root \
    "$D/frames_wb" --crop virtual --quiet --out "$D/q_frames_wb_aligned.h5"
fi
if [ "${DIAGNOSE:-0}" = 1 ]; then
  [ -f "$D/q_aligned_proc.h5" ] || python scripts/render.py "${M[@]}" --mode queries \
    --num-queries "$N" --scene-seed "$SEED" "${HARD[@]}" --set-query inplane_max_deg=0 --resume \
    --out "$D/q_aligned_proc.h5"
  [ -f "$D/q_plain.h5" ] || python scripts/render.py "${M[@]}" --mode queries --num-queries 15 \
    --scene-seed "$((SEED + 4))" --set-query photo_pool=$POOL --set-query purpose=test \
    --set-query inplane_max_deg=0 --resume --out "$D/q_plain.h5"
fi
if [ "$SET" = family-val ]; then
  [ -f "$D/q_rolled.h5" ] || python scripts/render.py "${M[@]}" --mode queries --num-queries 20 \
    --scene-seed 2 --set-query photo_pool=val --resume --out "$D/q_rolled.h5"
  echo "rendered: $D"; exit 0
fi
want q_box && [ ! -f "$D/q_box.h5" ] && python scripts/render.py "${M[@]}" --mode queries --num-queries "$N" \
  --scene-seed "$((SEED + 10))" "${HARD[@]}" "${CLUTTER[@]}" --set-query crop=bbox \
  --set-query inplane_max_deg=180 \
  --resume --out "$D/q_box.h5"
want t_l2_ip36 && [ ! -f "$D/t_l2_ip36.h5" ] && python scripts/render.py "${M[@]}" --preset custom --level 2 \
  --hemisphere upper --inplane-steps 36 --resume --out "$D/t_l2_ip36.h5"
want t_l2_ip36_bbox && [ ! -f "$D/t_l2_ip36.bbox.h5" ] && python -m matcher.recrop "$D/t_l2_ip36.h5" \
  "$D/t_l2_ip36.bbox.h5" --size 224 --scale 1.0 --quiet
echo "rendered: $D"
