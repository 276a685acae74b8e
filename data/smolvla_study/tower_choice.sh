#!/bin/bash
# issue 25: which SmolVLM vision tower sees best? Seeing loss only, 1000 steps at batch 32, 300 fresh scenes.
cd /work/main
export OMP_NUM_THREADS=1 MUJOCO_GL=egl HF_HUB_OFFLINE=1
probe() {  # name, extra args
  out=workspace/probe/smolvlm_towers/$1
  [ -f $out/done ] && return 0
  /usr/bin/time -f "wall_s=%e" .venv/bin/python -m course_lib.smolvla.vlm --output-dir $out \
    --render-cache workspace/checkpoints/render_cache --steps 1001 --tower-steps 1000 --eval-every 250 \
    --threads 1 "${@:2}" > $out.log 2>&1 && touch $out/done
}
probe p16_w64
probe p8_w64 --patch-size 8
probe p16_w128 --vision-hidden 128
probe p16_w64_l4 --vision-layers 4
echo probes done
