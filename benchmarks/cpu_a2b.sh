#!/usr/bin/env bash
# The CPU learning run of issue 14: `mini` on place_a2b_left, stages 0, 1, (2) and 3 in a row, then closed
# loop on 64 held-out layouts with the model's own sketches and with ground-truth ones, the open-loop
# diagnostics and stage 1's grounding report.
#   data      EPISODES noisy expert episodes (DART, --action-noise) + 32 held-out ones (seed 7); REF_BOX=1
#             gives their sketches a second box, the block the goal is placed against (session 14;
#             `--reference-box` for generate and the closed loop)
#   stage 0   the vision tower pre-trained to locate the named blocks and the sketch's points
#   stage 1   grounding / pointing / planning questions answered in text, on the frozen stage-0 tower
#   stage 2   (S2_STEPS > 0) the reasoning-to-sketch samples alone, on S2_DATA (default: the training
#             episodes; more layouts than stage 3 uses), tower and action expert frozen
#   stage 3   reasoning part + action part in every update (data.action_text_len), from the last export;
#             S3_LLM_LR sets the LLM's rate (after stage 2: 1e-4 keeps its sketches, RESULTS session 13);
#             S3_EXTRA adds overrides (e.g. "--config.data.replay_share=0.5", the stage-1 replay)
#   closed loop  EXEC=N executes N actions of every chunk (`--replan-every N`; default the whole chunk);
#             ROWS picks the rows (default "own gt"; `grounded` = own sketches with --ground-sketch)
# Every phase leaves a marker in $W and is skipped when rerun (train.main resumes from its checkpoint),
# so an interrupted run goes on where it stopped; each phase logs to $W/<phase>.log. Results:
# $W/report.txt. The defaults are the best CPU pipeline so far (benchmarks/RESULTS.md, sessions 11-12:
# 28/64 with ground-truth sketches, 1/64 with its own; more layouts did worse in this step budget).
#   bash benchmarks/cpu_a2b.sh          (W=runs/cpu_a2b; on 2 cores: data 5 min, stage 0 7, stage 1 32-50,
#                                        stage 3 44, closed loop and report 15)
#   S1_STEPS=2500 STEPS=2000 SHARE=0.25 S3_LLM_LR=1e-4 S3_EXTRA="--config.data.replay_share=0.5" EXEC=1 \
#     bash benchmarks/cpu_a2b.sh        (session 24: the GPU recipe's share, rate and replay, one action per chunk)
#   S2_STEPS=1200 S2_DATA=runs/a2bl_tr2k S3_LLM_LR=1e-4 bash benchmarks/cpu_a2b.sh   (session 13: + stage 2
#                                        on 1,981 layouts, 49 min; stage 3 then 30)
#   EPISODES=8 PT_HELD_OUT=2 PT_STEPS=4 S1_STEPS=2 S2_STEPS=2 STEPS=2 ENVS=2 W=/tmp/smoke bash benchmarks/cpu_a2b.sh   (smoke)
set -euo pipefail
W=${W:-runs/cpu_a2b} EPISODES=${EPISODES:-350} PT_STEPS=${PT_STEPS:-2000} S1_STEPS=${S1_STEPS:-3000}
STEPS=${STEPS:-2500} SHARE=${SHARE:-0.1} ENVS=${ENVS:-64} PY=${PY:-python} S2_STEPS=${S2_STEPS:-0}
RB=(); (( ${REF_BOX:-0} )) && RB=(--reference-box)
mkdir -p "$W"
phase() { [ -f "$W/$1.done" ] && echo "$1: done before, skipped" && return 1; echo "[$(date +%T)] $1"; }
fin() { touch "$W/$1.done"; }

if phase data; then
  $PY -m mjx_envs.generate --task place_a2b_left --episodes "$EPISODES" --image-size 64 --out "$W/train" \
    --action-noise 0.03 --no-progress --overwrite "${RB[@]}"
  $PY -m mjx_envs.generate --task place_a2b_left --episodes 32 --seed 7 --image-size 64 --out "$W/heldout" \
    --no-progress --overwrite "${RB[@]}"
  fin data
fi
if phase stage0; then
  $PY -m train.pretrain_vision --config configs/stage1.py:mini --data "$W/train" --out "$W/stage0" \
    --steps "$PT_STEPS" --batch 32 --held_out "${PT_HELD_OUT:-30}" > "$W/stage0.log" 2>&1 || { tail -n 20 "$W/stage0.log"; exit 1; }
  tail -n 1 "$W/stage0.log"
  fin stage0
fi
train() {  # $1 = run, $2 = stage, rest = overrides (a key given again there wins: stage 2 sets its own
           # data.path and optimizer.frozen); by default the training episodes, the stage-0 tower frozen
  $PY -m train.main --config "configs/stage$2.py:mini" --workdir "$W/$1" --config.data.path="$W/train" \
    --config.optimizer.frozen="('vision',)" --config.log_every=50 --config.checkpoint_every=200 \
    --config.tensorboard=False "${@:3}" > "$W/$1.log" 2>&1 || { tail -n 20 "$W/$1.log"; exit 1; }
  grep '^final:' "$W/$1.log"
  $PY -m train.export --workdir "$W/$1" --out "$W/$1/export" --overwrite
}
if phase stage1; then
  train stage1 1 --config.init_from="$W/stage0" --config.num_train_steps="$S1_STEPS" --config.batch_size=16 \
    --config.data.max_len=320
  fin stage1
fi
INIT=$W/stage1/export
if (( S2_STEPS > 0 )); then
  if phase stage2; then
    train stage2 2 --config.init_from="$INIT" --config.num_train_steps="$S2_STEPS" \
      --config.data.path="${S2_DATA:-$W/train}" --config.optimizer.frozen="('vision', 'expert')" \
      --config.data.tasks="('place_a2b_left',)" --config.data.max_len=528
    fin stage2
  fi
  INIT=$W/stage2/export
fi
S3_LR=(); [ -n "${S3_LLM_LR:-}" ] && S3_LR=(--config.optimizer.lr.llm="$S3_LLM_LR")
if phase stage3; then
  train stage3 3 --config.init_from="$INIT" --config.num_train_steps="$STEPS" "${S3_LR[@]}" \
    --config.data.tasks="('place_a2b_left',)" --config.data.reasoning_share="$SHARE" --config.data.max_len=528 \
    --config.data.sketch_state=True --config.augment.point_radius=1.0 --config.data.action_text_len=64 \
    ${S3_EXTRA:-}
  fin stage3
fi
EX=(); [ -n "${EXEC:-}" ] && EX=(--replan-every "$EXEC")
ev() {  # $1 = row, rest = evaluate options; the same 64 held-out layouts (--seed 1000) for every row
  phase "eval_$1" || return 0
  $PY -m mjx_envs.evaluate --task place_a2b_left --policy "$W/stage3/export" --num-envs "$ENVS" --chunk 16 \
    --seed 1000 --no-progress --out "$W/eval_$1.json" "${RB[@]}" "${EX[@]}" "${@:2}" | tail -n 2
  fin "eval_$1"
}
declare -A OPT=([own]="" [grounded]="--ground-sketch" [gt]="--hitl gt")
for row in ${ROWS:-own gt}; do
  [[ -v OPT[$row] ]] || { echo "cpu_a2b.sh: unknown row '$row' in ROWS (own, grounded, gt)" >&2; exit 2; }
  ev "$row" ${OPT[$row]}
done
if phase report; then
  $PY - "$W" <<'EOF' | tee "$W/report.txt"
import json, sys
from sketcher_jax.agent import Policy, format_grounding, format_report, grounding_report, open_loop_report
w = sys.argv[1]
for row in ("own", "grounded", "gt"):
    try:
        m = json.load(open(f"{w}/eval_{row}.json"))
    except FileNotFoundError:
        continue
    print(row, {k: m.get(k) for k in ("success_rate", "success_ci95", "num_envs", "failures", "parse_failure_rate")})
print("stage 1", format_grounding(grounding_report(Policy.load(f"{w}/stage1/export"), f"{w}/heldout", num_samples=48)))
print(format_report(open_loop_report(Policy.load(f"{w}/stage3/export"), f"{w}/heldout", num_samples=64, seed=0)))
EOF
  fin report
fi
