#!/usr/bin/env bash
# What stage 3 keeps of stage 1's grounding (issue 14, RESULTS "CPU: what stage 3 keeps of stage 1's
# grounding"): `tiny` stage 1 on EPISODES place_a2b_left layouts until it memorises their answers, then
# five stage-3 recipes of S3 updates from its export, and every export asked stage 1's box and point
# questions again on the same layouts (`grounding_report`, greedy). Each phase is skipped when its export
# exists, so an interrupted run goes on where it stopped. On 2 cores: about 25 min.
#   bash benchmarks/cpu_forgetting.sh                                  (W=runs/forgetting)
#   EPISODES=2 S1=2 S3=2 QUESTIONS=4 W=/tmp/forget bash benchmarks/cpu_forgetting.sh   (smoke)
set -euo pipefail
W=${W:-runs/forgetting} PY=${PY:-python} EPISODES=${EPISODES:-24} S1=${S1:-800} S3=${S3:-400}
T() { echo "[$(date +%T)] $*"; }
[ -d $W/train ] || { T data; $PY -m mjx_envs.generate --task place_a2b_left --episodes $EPISODES --image-size 64 \
  --out $W/train --no-progress --overwrite; }
common=(--config.data.path=$W/train --config.log_every=50 --config.checkpoint_every=100000 --config.tensorboard=False)
run() {  # $1 = name, $2 = stage, rest = overrides
  local name=$1 stage=$2; shift 2; [ -d $W/$name/export ] && return; T "stage $stage: $name"
  $PY -m train.main --config configs/stage$stage.py:tiny --workdir $W/$name "${common[@]}" "$@" > $W/$name.log 2>&1 \
    || { tail -n 20 $W/$name.log; exit 1; }
  grep '^final:' $W/$name.log
  $PY -m train.export --workdir $W/$name --out $W/$name/export --overwrite > /dev/null
}
run stage1 1 --config.num_train_steps=$S1 --config.batch_size=16
s3=(--config.init_from=$W/stage1/export --config.num_train_steps=$S3 --config.optimizer.lr.llm=1e-4
    --config.data.reasoning_share=0.25)  # the GPU recipe's LLM rate and reasoning share
frozen="--config.optimizer.frozen=('vision',)"
run tower_trained 3 "${s3[@]}"
run tower_frozen 3 "${s3[@]}" "$frozen"
run frozen_ki 3 "${s3[@]}" "$frozen" --config.model.knowledge_insulation=True
run frozen_parts 3 "${s3[@]}" "$frozen" --config.data.action_text_len=64
run frozen_replay 3 "${s3[@]}" "$frozen" --config.data.action_text_len=64 --config.data.replay_share=0.5
T reports
$PY - $W ${QUESTIONS:-48} stage1 tower_trained tower_frozen frozen_ki frozen_parts frozen_replay <<'PY' | tee $W/report.txt
import json, sys
from sketcher_jax.agent import Policy, format_grounding, grounding_report
W, n, runs = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
for run in runs:
    report = grounding_report(Policy.load(f"{W}/{run}/export"), f"{W}/train", num_samples=n)
    print(run, format_grounding(report)); print(json.dumps({"run": run, "grounding": report}), flush=True)
PY
T done
