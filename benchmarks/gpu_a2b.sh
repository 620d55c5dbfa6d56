#!/usr/bin/env bash
# One device call (< 10 min on an H100): MJX data for place_a2b_left/right (+ held-out episodes), the full
# model and the pi0-style baseline trained side by side on the one GPU, then closed-loop evaluation of
# every row in parallel processes, open-loop diagnostics and a few MP4s. S1_STEPS > 0 trains stage 1 (the
# grounding / pointing corpus of the same episodes) first and starts `full` from its export; BASELINE=0
# skips the pi0-style baseline (one training gets the whole GPU); ROWS picks the evaluations. A second
# call on the same warm machine reuses the data and every export already there. PT_STEPS > 0 first
# pre-trains the vision tower (train.pretrain_vision, stage 0) and starts the next stage from it; STAGE3=0
# stops after stage 1 and its grounding report; S2_STEPS > 0 trains stage 2 (the reasoning samples alone,
# tower and expert frozen; S2_END stops it) between stage 1 and stage 3 and reports its sketches open loop;
# S1_REPORT=0 skips stage 1's grounding report (with S1_STEPS, stage 3's `full` answers the same questions
# after training: grounding_full.txt, what stage 3 kept); S1_EXTRA / S2_EXTRA / S3_EXTRA add stage-1 / stage-2 /
# stage-3 overrides (S3_EXTRA goes to both stage-3 runs; the pi0-style baseline starts from the stage-0
# tower too). ALTS="name=overrides;name2=overrides2" trains more stage-3 runs beside `full`, each from the
# same export with S3_EXTRA + its overrides (controlled comparisons and the trained ablations, e.g.
# "ki=--config.model.knowledge_insulation=True;no_spatial=--config.data.spatial_reasoning=False"); ROWS
# names `name` (its own sketches) and `name_gt` (ground-truth sketches) to evaluate it. NOISE=M injects
# demonstration noise of M metres into the training episodes (`mjx_envs.generate --action-noise`, DART;
# held-out episodes stay clean); NOISE_<task>=M overrides it for one task. REF_BOX=1 gives the sketches
# the reference block's box (`--reference-box`, for generation and the closed loop).
# RESUME=1 (a second call on the same warm machine) resumes every stage-3 run from its checkpoint up to
# STEPS (keep STEPS the same in both calls: one schedule) and evaluates again; stage 0 and stage 1 are
# reused as the first call left them. A call whose END leaves under 30 s after stage 3 skips the
# evaluations (it only trains; the next resumes). The call stops when stage 0 ran under half its steps
# before PT_END: every later stage would start from an untrained tower.
# Everything lands in $OUT/a2b.tgz (re-packed after every phase, so a cut-off call still brings back what
# finished). EXEC=N executes N actions of every chunk in every row (`--replan-every N`; the full_replan row
# keeps REPLAN); SEED picks the held-out layouts (default 1000). Rows `full_grounded` / `<alt>_grounded`
# evaluate with `--ground-sketch` (the model re-answers stage 1's box and point questions for its sketch).
# DIAG=0 skips the open-loop and grounding reports (closed loop only). Row `hitl_target` is the oracle
# human correcting every sketch the failure attribution calls off target (`--hitl oracle_target`), where
# `hitl_oracle` corrects only a wrong box.
# Rows `full_int8` / `<alt>_int8` evaluate with int8 weight-only trunk matrices (`--quantize int8`) and
# report, open loop on the held-out episodes, how far int8 is from the export's own weights (agreement).
# The session-23 recipe (place_a2b, 25 % with its own sketches) is benchmarks/a2b_recipe.sh.
#   source .whl/setup.sh && bash benchmarks/gpu_a2b.sh                       (GPU, defaults below)
#   VARIANT=tiny SIZE=64 EPISODES=4 HELDOUT=2 STEPS=4 ENVS=2 OUT=/tmp/o bash benchmarks/gpu_a2b.sh   (CPU smoke)
set -uo pipefail
export XLA_PYTHON_CLIENT_PREALLOCATE=false TF_CPP_MIN_LOG_LEVEL=2
VARIANT=${VARIANT:-small} SIZE=${SIZE:-112} EPISODES=${EPISODES:-1000} HELDOUT=${HELDOUT:-32}
STEPS=${STEPS:-3000} ENVS=${ENVS:-128} REPLAN=${REPLAN:-3} S1_STEPS=${S1_STEPS:-0} BASELINE=${BASELINE:-1}
BATCH=${BATCH:-32} ROWS=${ROWS:-full gt_upper pi0_baseline full_replan no_sketch_eval hitl_oracle}
BUDGET=${BUDGET:-600} END=${END:-$(( BUDGET - 35 ))} TRAIN_END=${TRAIN_END:-$(( END - 195 ))}  # seconds from start
read -ra TASKS <<< "${TASKS:-place_a2b_left place_a2b_right}"
RB=(); (( ${REF_BOX:-0} )) && RB=(--reference-box)
T0=$(date +%s) R=/tmp/a2b
O=$R/o; mkdir -p $R/data $O "$OUT"
left() { local s=$(( $1 - ($(date +%s) - T0) )); echo $(( s > 5 ? s : 5 )); }
el() { echo "[$(( $(date +%s) - T0 )) s] $*" | tee -a $O/phases.log; tar czf "$OUT/a2b.tgz" -C $R o 2>/dev/null; }

el "data: ${TASKS[*]} x $EPISODES train + $HELDOUT held-out episodes at $SIZE px"
[ -d $R/data/train ] && el "data: reusing $R/data" || {
for t in "${TASKS[@]}"; do
  n=NOISE_$t
  python -m mjx_envs.generate --task $t --episodes $EPISODES --out $R/data/$t --image-size $SIZE --chunk 200 \
    --action-noise ${!n:-${NOISE:-0}} --no-progress "${RB[@]}" > $O/gen_$t.log 2>&1 &
  python -m mjx_envs.generate --task $t --episodes $HELDOUT --out $R/data/heldout_$t --image-size $SIZE \
    --seed 7 --chunk 200 --no-progress "${RB[@]}" > $O/gen_heldout_$t.log 2>&1 &
done
wait
python - "$R/data" "${TASKS[@]}" <<'EOF'
import sys
from sketcher_jax.data import merge_datasets
root, tasks = sys.argv[1], sys.argv[2:]
info = merge_datasets(f"{root}/train", [f"{root}/{t}" for t in tasks], name="a2b")  # shards hard-linked
print("merged", info["num_episodes"], "episodes")
EOF
}

diagnose() {  # $1 = run, $2 = dataset name: open-loop report (held-out vs training episodes)
  timeout -s INT $(left $END) python - $R $1 $2 > $O/diagnostics_$1_$2.txt 2>&1 <<'EOF'
import json, sys
from sketcher_jax.agent import Policy, format_report, open_loop_report
root, run, data = sys.argv[1:]
policy = Policy.load(f"{root}/{run}/export")  # ground: also its sketches after --ground-sketch
report = open_loop_report(policy, f"{root}/data/{data}", num_samples=64, seed=0, ground=True)
print(f"{run} on {data}"); print(format_report(report)); print(json.dumps(report))
EOF
}
grounding() {  # $1 = run: its greedy answers to stage 1's grounding questions (held-out, then training)
  timeout -s INT $(left $END) python - $R/$1/export $R/data/heldout_${TASKS[0]} $R/data/${TASKS[0]} \
    > $O/grounding_$1.txt 2>&1 <<'EOF'
import json, sys
from sketcher_jax.agent import Policy, format_grounding, grounding_report
policy = Policy.load(sys.argv[1])
for data in sys.argv[2:]:
    report = grounding_report(policy, data, num_samples=96)
    print(data, format_grounding(report)); print(json.dumps(report), flush=True)
EOF
}
train() {  # $1 = row name, $2 = stop time (s from start), $3 = stage, rest = config overrides
  if (( ${RESUME:-0} )) && [ "$3" = 3 ]; then el "train $1: resuming from its checkpoint (a previous call on this machine)"
  elif [ -d $R/$1/export ]; then el "train $1: reusing $R/$1/export (a previous call on this machine)"; return
  fi
  timeout -s TERM $(left $2) python -m train.main --config configs/stage$3.py:$VARIANT --workdir $R/$1 \
    --config.data.path=$R/data/train --config.num_train_steps=$STEPS --config.log_every=100 \
    --config.checkpoint_every=100000 --config.tensorboard=False --config.data.episode_cache=2100 \
    --config.batch_size=${TRAIN_BATCH:-$BATCH} "${@:4}" > $O/train_$1.log 2>&1
  echo "train $1 exit $?" >> $O/phases.log; cp $R/$1/metrics.jsonl $O/metrics_$1.jsonl
  python -m train.export --workdir $R/$1 --out $R/$1/export --overwrite > $O/export_$1.log 2>&1
}
CORPUS=0
if (( S1_STEPS > 0 )) && [ ! -d $R/stage1/export ]; then  # stage 1's corpus, built on the CPU beside stage 0
  python - $R/data/train $VARIANT > $O/corpus.log 2>&1 <<'EOF' &
import sys, time
from configs.stage1 import get_config
from sketcher_jax.models import get_model_config
from train.input import stage1_corpus
t, cfg = time.time(), get_config(sys.argv[2])
cfg.data.path = sys.argv[1]
path = stage1_corpus(cfg, get_model_config(sys.argv[2]).vision.image_size)
print(f"stage-1 corpus {path} in {time.time() - t:.0f} s")
EOF
  CORPUS=$!
fi
INIT=()
if (( ${PT_STEPS:-0} > 0 )); then  # stage 0: the vision tower pre-trained to locate named objects
  el "train: vision pre-training ($PT_STEPS steps)"
  [ -d $R/pretrain ] || timeout $(left ${PT_END:-$(( TRAIN_END / 4 ))}) python -m train.pretrain_vision \
    --config configs/stage$( (( S1_STEPS > 0 )) && echo 1 || echo 3 ).py:$VARIANT --data $R/data/train \
    --out $R/pretrain --steps $PT_STEPS --batch ${PT_BATCH:-128} --lr ${PT_LR:-1e-3} --held_out ${PT_HELD_OUT:-64} > $O/pretrain_vision.txt 2>&1
  [ -d $R/pretrain ] && INIT=(--config.init_from=$R/pretrain)
  el "stage 0: $( { grep -o 'mean guess.*' $O/pretrain_vision.txt; grep 'step [0-9]*:\|stopped' $O/pretrain_vision.txt |
    tail -2; } | tr -s '\n ' '  ')"
  PT_DONE=$(grep -o '"step": [0-9]*' $O/pretrain_vision.txt | tail -1 | grep -o '[0-9]*$')
  if (( ${PT_DONE:-0} < PT_STEPS / 2 )); then  # later stages on an untrained tower would measure nothing
    el "stage 0 ran ${PT_DONE:-0} of $PT_STEPS steps before PT_END: stopping (raise PT_END)"; exit 1
  fi
fi
PT_INIT=("${INIT[@]}")
(( CORPUS )) && { wait $CORPUS; el "$(tail -n 1 $O/corpus.log)"; }
if (( S1_STEPS > 0 )); then
  S1_END=${S1_END:-$(( TRAIN_END / 3 ))}
  el "train: stage 1 ($S1_STEPS steps, stopped at $S1_END s)"
  TRAIN_BATCH=${S1_BATCH:-$BATCH} train stage1 $S1_END 1 --config.num_train_steps=$S1_STEPS \
    --config.data.max_len=${S1_LEN:-320} "${INIT[@]}" ${S1_EXTRA:-}
  INIT=(--config.init_from=$R/stage1/export)
  [ -s $O/grounding_stage1.txt ] || (( ! ${S1_REPORT:-1} )) || grounding stage1 &
fi
if (( ! ${STAGE3:-1} )); then  # STAGE3=0: stage 1 and its grounding report only
  wait; cat $O/grounding_*.txt; el done; exit 0
fi
if (( ${S2_STEPS:-0} > 0 )); then  # stage 2: the reasoning-to-sketch samples alone (tower and expert frozen)
  S2_END=${S2_END:-$(( TRAIN_END / 2 ))}
  el "train: stage 2 ($S2_STEPS steps, stopped at $S2_END s)"
  TRAIN_BATCH=${S2_BATCH:-$BATCH} train stage2 $S2_END 2 --config.num_train_steps=$S2_STEPS "${INIT[@]}" \
    --config.optimizer.frozen="('vision', 'expert')" ${S2_EXTRA:-}
  INIT=(--config.init_from=$R/stage2/export)
  [ -s $O/diagnostics_stage2_heldout_${TASKS[0]}.txt ] || diagnose stage2 heldout_${TASKS[0]} &  # its sketches
fi
IFS=';' read -ra ALT <<< "${ALTS:-}"  # "name=overrides" each
el "train: full$( (( BASELINE )) && echo ' and pi0_baseline') ${ALT[*]%%=*} side by side ($STEPS steps, stopped at $TRAIN_END s)"
train full $TRAIN_END 3 "${INIT[@]}" ${S3_EXTRA:-} &
(( BASELINE )) && train pi0_baseline $TRAIN_END 3 --config.data.reasoning=False "${PT_INIT[@]}" ${S3_EXTRA:-} &
for a in "${ALT[@]}"; do train ${a%%=*} $TRAIN_END 3 "${INIT[@]}" ${S3_EXTRA:-} ${a#*=} & done
wait

if (( $(left $END) < 30 )); then  # a call that only trains (the next one resumes with RESUME=1 and evaluates)
  el "eval: skipped, $(left $END) s left before END"; exit 0
fi
el "eval: $ENVS held-out envs per task and row ($(left $END) s left; three rows + two diagnostics took about 130 s in GPU call 3, six + two did not finish in 118 s in call 5)"
EX=(); [ -n "${EXEC:-}" ] && EX=(--replan-every $EXEC)  # actions executed per chunk in every row
ev() {  # $1 = row, $2 = run, $3 = task, rest = evaluate options
  timeout -s INT $(left $END) python -m mjx_envs.evaluate --task $3 --policy $R/$2/export --num-envs $ENVS \
    --chunk $ENVS --seed ${SEED:-1000} --no-progress --out $O/eval_$1_$3.json "${RB[@]}" "${EX[@]}" "${@:4}" \
    > $O/eval_$1_$3.log 2>&1
}
on() { [[ " $ROWS " == *" $1 "* ]]; }
for t in "${TASKS[@]}"; do  # every row on the first task, the main comparison on the others
  on full && ev full full $t --video $O/video --video-envs 2 &
  on full_grounded && ev full_grounded full $t --ground-sketch &
  on full_int8 && ev full_int8 full $t --quantize int8 --diagnostics $R/data/heldout_$t --diagnostics-samples 32 &
  [ $t = ${TASKS[0]} ] || continue
  on gt_upper && ev gt_upper full $t --hitl gt &
  (( BASELINE )) && on pi0_baseline && ev pi0_baseline pi0_baseline $t &
  for a in "${ALT[@]%%=*}"; do
    on $a && ev $a $a $t &
    on ${a}_gt && ev ${a}_gt $a $t --hitl gt &
    on ${a}_grounded && ev ${a}_grounded $a $t --ground-sketch &
    on ${a}_int8 && ev ${a}_int8 $a $t --quantize int8 --diagnostics $R/data/heldout_$t --diagnostics-samples 32 &
  done
  (( BASELINE )) && on pi0_baseline_replan && ev pi0_baseline_replan$REPLAN pi0_baseline $t --replan-every $REPLAN &
  on full_replan && ev full_replan$REPLAN full $t --replan-every $REPLAN &
  on no_sketch_eval && ev no_sketch_eval full $t --ablate no_sketch &
  on hitl_oracle && ev hitl_oracle full $t --hitl oracle &
  on hitl_target && ev hitl_target full $t --hitl oracle_target &
done
if (( ${DIAG:-1} )); then  # DIAG=0: closed loop only (the open-loop and grounding reports take GPU time too)
  diagnose full heldout_${TASKS[0]} &
  (( S1_STEPS > 0 )) && grounding full &  # what stage 3 kept of stage 1's grounding
  (( BASELINE )) && diagnose pi0_baseline heldout_${TASKS[0]} &
  for a in "${ALT[@]%%=*}"; do
    diagnose $a heldout_${TASKS[0]} &
    (( S1_STEPS > 0 )) && grounding $a &
  done
  (( ${DIAG_TRAIN:-1} )) && diagnose full ${TASKS[0]} &
fi
wait
head -n 12 $O/diagnostics_*.txt 2>/dev/null; cat $O/grounding_*.txt 2>/dev/null
python - $O <<'EOF'
import glob, json, sys
for f in sorted(glob.glob(f"{sys.argv[1]}/eval_*.json")):
    m = json.load(open(f))
    keys = ("success_rate", "success_ci95", "subtask_completion", "grasp_funnel", "failures", "parse_failures",
            "fallbacks", "reasoning_calls_per_episode")
    print(f.rsplit("/", 1)[-1], {k: m.get(k) for k in keys})
    if "open_loop" in m:
        print(json.dumps(m["open_loop"], indent=None)[:3000])
EOF
el done
