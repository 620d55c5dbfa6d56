# The multi-subtask recipe (issue 14's stack_blocks / place_cups_on_plates / pick_place_referring targets):
# benchmarks/a2b_recipe.sh's stages and overrides on the three longer tasks, stack_blocks first (the first
# task gets every row), its DART noise at 2 cm (3 cm drops a third of the stacks, 2 cm 1 of 16), stages 0
# and 1 at 2,000 updates, and `full` trained alone (41 micro-steps/s on an H100, against 17 each for three
# runs side by side: RESULTS, session 26) for 10,000 updates, since 3,500 left its placements too coarse to
# stack. Source it, then three calls on one warm machine (variables set after `source` override these):
#   source benchmarks/multi_recipe.sh && bash benchmarks/gpu_a2b.sh          # A: data, stage 0, 1, 3 ...
#   source benchmarks/multi_recipe.sh && RESUME=1 TRAIN_END=560 END=580 bash benchmarks/gpu_a2b.sh  # B
#   source benchmarks/multi_recipe.sh && RESUME=1 TRAIN_END=200 END=560 BUDGET=565 bash benchmarks/gpu_a2b.sh
# B only trains (its END leaves no time for evaluations); C finishes stage 3 and evaluates ROWS. The
# ablations train beside `full` with ALTS (e.g. "task_level=--config.data.task_level_sketch=True") and
# BASELINE=1 (the pi0-style baseline), at the cost above. Session 26's calls (3,500 updates, three runs
# started side by side, then `full` alone) are in RESULTS.
source "$(dirname "${BASH_SOURCE[0]}")/a2b_recipe.sh"
export TASKS="stack_blocks place_cups_on_plates pick_place_referring" NOISE_stack_blocks=0.02 STEPS=10000
export PT_STEPS=2000 PT_END=300 S1_STEPS=2000 S1_END=500 BASELINE=0 DIAG=0 ALTS=""
export ROWS="full full_grounded gt_upper"
