# The multi-subtask recipe (issue 14's stack_blocks / place_cups_on_plates targets): benchmarks/a2b_recipe.sh's
# stages and overrides on the two-subtask tasks, stack_blocks first (the first task gets every row), its DART
# noise at 2 cm (3 cm drops a third of the stacks, 2 cm 1 of 16), stage 0 at 2,000 steps, stage 1 at 1,000
# updates (held-out box centre 0.74 px, as good as 2,000 gave), and `full` trained alone for 6,000 updates
# (3,500 over three tasks left its placements too coarse to stack). Two calls on one warm machine, sized by
# session 28's phase times on an H200 (RESULTS): data 137 s, stage 0 about 150 s from cold, stage 1 about
# 150 s, stage 3 53 micro-steps/s after about a minute of start-up (41 on an H100), evaluations about 220 s:
#   source benchmarks/multi_recipe.sh && bash benchmarks/gpu_a2b.sh                 # A: data, stage 0, 1, 3 (585 s)
#   source benchmarks/multi_recipe.sh && RESUME=1 TRAIN_END=230 END=500 BUDGET=510 bash benchmarks/gpu_a2b.sh  # B
# A only trains (its END leaves no time for evaluations); B finishes stage 3 and evaluates ROWS. Add
# pick_place_referring to TASKS for its rows (about 70 s more data). The ablations train beside `full` with
# ALTS (e.g. "task_level=--config.data.task_level_sketch=True") and BASELINE=1 (the pi0-style baseline), at
# 2.4 times the stage-3 time (17 micro-steps/s each side by side on an H100: RESULTS, session 26).
source "$(dirname "${BASH_SOURCE[0]}")/a2b_recipe.sh"
export TASKS="stack_blocks place_cups_on_plates" NOISE_stack_blocks=0.02 STEPS=6000
export PT_STEPS=2000 PT_END=300 S1_STEPS=1000 S1_END=450 BASELINE=0 DIAG=0 ALTS=""
export ROWS="full full_grounded gt_upper"
