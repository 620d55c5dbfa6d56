# The multi-subtask recipe (issue 14's stack_blocks / place_cups_on_plates / pick_place_referring targets):
# benchmarks/a2b_recipe.sh's stages and overrides on the three longer tasks, stack_blocks first (the first
# task gets every row), its DART noise at 2 cm (3 cm drops a third of the stacks, 2 cm 1 of 16), stages 0
# and 1 at 2,000 updates (the data takes 3 tasks' episodes, about 200 s instead of 120), and two
# stage-3 runs beside `full`: the task-level sketch (one sketch per episode, the paper's row) and the
# pi0-style baseline (no reasoning, no sketch; same data, stage-0 tower and steps). Source it, then three
# calls on one warm machine (variables set after `source` override the recipe's):
#   source benchmarks/multi_recipe.sh && bash benchmarks/gpu_a2b.sh                # A: data .. stage 3
#   source benchmarks/multi_recipe.sh && RESUME=1 TRAIN_END=440 END=580 BUDGET=585 \
#     ROWS="full full_grounded" bash benchmarks/gpu_a2b.sh                         # B: stage 3, `full`
#   source benchmarks/multi_recipe.sh && TRAIN_END=10 END=540 BUDGET=545 bash benchmarks/gpu_a2b.sh  # C
# C reuses every export and the data (no RESUME: nothing trains). With TASKS reordered, the first-task
# rows (gt_upper, task_level, ...) run on another task.
source "$(dirname "${BASH_SOURCE[0]}")/a2b_recipe.sh"
export TASKS="stack_blocks place_cups_on_plates pick_place_referring" NOISE_stack_blocks=0.02
export PT_STEPS=2000 PT_END=320 S1_STEPS=2000 S1_END=480 BASELINE=1 DIAG=0 ALTS="task_level=--config.data.task_level_sketch=True"
export ROWS="pi0_baseline gt_upper hitl_target no_sketch_eval task_level"
