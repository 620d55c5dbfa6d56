# The place_a2b recipe of RESULTS "GPU, 2026-12-22 (session 23)": `small` at 112 px, 800 layouts per task
# with DART noise, stage 0 (the tower locates named objects), stage 1 (grounding / pointing answers, tower
# frozen), then stage 3 with the tower frozen, two-part batches, the sketch in the state and half of the
# reasoning part replaying stage 1 (`full`), beside the same without the replay (`noreplay`); every row
# executes one action per chunk (EXEC=1). Source it, then run the two calls on one warm machine:
#   source benchmarks/a2b_recipe.sh && bash benchmarks/gpu_a2b.sh                      # A: data .. stage 3
#   source benchmarks/a2b_recipe.sh && RESUME=1 TRAIN_END=390 END=575 BUDGET=580 bash benchmarks/gpu_a2b.sh  # B
# Any variable set on the command line after `source` overrides the recipe's (ALTS, ROWS, STEPS, ...).
# Session 25's ablation table (RESULTS "GPU, 2026-12-22 (session 25)") trained two ablations beside `full`:
#   A="no_sketch_image=--config.data.sketch_image=False;no_spatial=--config.data.spatial_reasoning=False"
#   source benchmarks/a2b_recipe.sh && ALTS="$A" bash benchmarks/gpu_a2b.sh
#   source benchmarks/a2b_recipe.sh && ALTS="$A" RESUME=1 TRAIN_END=470 END=580 BUDGET=585 DIAG=0 \
#     ROWS="full full_grounded no_sketch_image no_spatial gt_upper" bash benchmarks/gpu_a2b.sh
#   source benchmarks/a2b_recipe.sh && ALTS="$A" TRAIN_END=10 END=285 BUDGET=290 DIAG_TRAIN=0 \
#     ROWS="hitl_oracle no_sketch_eval full_int8 no_sketch_image_grounded no_spatial_grounded" bash benchmarks/gpu_a2b.sh
#   then `python benchmarks/a2b_table.py $OUT/o --out DIR` (table.json / table.md / chart.png).
export TASKS="place_a2b_left place_a2b_right" VARIANT=small SIZE=112 EPISODES=800 NOISE=0.03
export PT_STEPS=2500 PT_LR=5e-4 PT_END=300 S1_STEPS=2500 S1_BATCH=64 S1_END=520
export S1_EXTRA="--config.optimizer.frozen=('vision',)" STEPS=4000 BASELINE=0 EXEC=1
export TRAIN_END=${TRAIN_END:-570} END=${END:-575} BUDGET=${BUDGET:-585}
export S3_EXTRA="--config.data.sketch_state=True --config.augment.point_radius=1.0 --config.data.reasoning_share=0.25 \
--config.data.action_text_len=64 --config.optimizer.lr.llm=1e-4 --config.optimizer.frozen=('vision',) \
--config.data.replay_share=0.5"
export ALTS=${ALTS-"noreplay=--config.data.replay_share=0.0"}
export ROWS=${ROWS:-"full full_grounded gt_upper noreplay noreplay_gt hitl_oracle no_sketch_eval"}
