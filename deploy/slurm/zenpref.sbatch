#!/bin/bash
# A zenpref run on a SLURM allocation: router, learner, reward service, oracle and the
# evaluator on the first node; one actor per task on the other nodes (on the first too when
# the job has only one).
#   zenpref certs certs --actors 8 $(sinfo -h -N -o '--host %N' | sort -u)   # valid for any head node;
#       on a shared filesystem, readable by you only
#   zenpref config --preset quadruped-walk --method ours > config.json
#   sbatch --nodes=3 --ntasks-per-node=4 deploy/slurm/zenpref.sbatch config.json
#   sbatch --wait --overcommit --ntasks=5 deploy/slurm/zenpref.sbatch config.json   # one node
# From the environment: RUN_DIR (default runs/slurm-JOBID), CERTS (./certs), ZENPREF
# (.venv/bin/zenpref), ZENPREF_PORT (7447, the router's).
# Secure profile by default: mutual TLS, passwords, access control.
# Each actor is its own identity: the evaluator actor-0, task i of the actor step actor-(i+1);
# the router lets actor-i publish on traj/actor-i only. Make one per task beyond the first
# four (--actors = SLURM_NTASKS - 4) or add them with `zenpref certs add-actor actor-N certs`.
# The router also watches the run: it stops the run once it is over, and the job's exit status
# is the run's (0 finished). A learner, reward service or oracle that ends first fails the job.
#SBATCH --job-name=zenpref
#SBATCH --time=24:00:00
set -euo pipefail
CONFIG=${1:?usage: sbatch deploy/slurm/zenpref.sbatch CONFIG.json}
RUN_DIR=${RUN_DIR:-runs/slurm-$SLURM_JOB_ID}
ZENPREF=${ZENPREF:-.venv/bin/zenpref}
CERTS=${CERTS:-certs}
PORT=${ZENPREF_PORT:-7447}
# Refuse at once, not after the allocation started, if an actor lacks its identity.
for ((i = 0; i < SLURM_NTASKS - 4; i++)); do
    if ! grep -q "^actor-$i:" "$CERTS/credentials.txt" || [ ! -f "$CERTS/actor-$i-key.pem" ]; then
        echo "zenpref.sbatch: $CERTS has no identity actor-$i: zenpref certs add-actor actor-$i $CERTS" >&2
        exit 2
    fi
done
mkdir -p "$RUN_DIR"
cp "$CONFIG" "$RUN_DIR/config.json"
HEAD=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)
ROUTER="tls/$HEAD:$PORT"
# Since SLURM 21.08 a step takes all of the job's CPUs on its node unless it asks for
# --overlap (or --exact): without it every later step waits for the router's to end.
ON_HEAD=(srun --nodes=1 --ntasks=1 --overlap -w "$HEAD")

# The singleton roles share the head node (one srun step each, one task, named for its role:
# `squeue -s` lists them, `scancel JOB.STEP` stops one). Clients retry for
# a minute while the router comes up, so start order does not matter.
"${ON_HEAD[@]}" --job-name=router "$ZENPREF" router --listen "tls/0.0.0.0:$PORT" --secure "$CERTS" \
    --config "$RUN_DIR/config.json" --run-dir "$RUN_DIR" &
WATCHER=$!
ESSENTIAL=()
for role in learner oracle; do
    "${ON_HEAD[@]}" --job-name="$role" "$ZENPREF" "$role" --config "$RUN_DIR/config.json" \
        --run-dir "$RUN_DIR" --connect "$ROUTER" --secure "$CERTS" &
    ESSENTIAL+=("$!:$role")
done
"${ON_HEAD[@]}" --job-name=reward "$ZENPREF" reward --config "$RUN_DIR/config.json" \
    --run-dir "$RUN_DIR" --connect "$ROUTER" --secure "$CERTS" &
ESSENTIAL+=("$!:reward")
"${ON_HEAD[@]}" --job-name=actor-0 "$ZENPREF" actor --config "$RUN_DIR/config.json" \
    --id actor-0 --eval --run-dir "$RUN_DIR" --connect "$ROUTER" --secure "$CERTS" &
# Every other task is an actor; each fetches nothing but the config it was given. A lost actor
# (its step cancelled, its node gone) leaves the run going, as under `zenpref run`.
ACTORS=$((SLURM_NTASKS - 5))
ELSEWHERE=(--exclude="$HEAD")
[ "$SLURM_JOB_NUM_NODES" -gt 1 ] || ELSEWHERE=()
if [ "$ACTORS" -gt 0 ]; then
    srun --job-name=actors --ntasks="$ACTORS" --overlap "${ELSEWHERE[@]}" bash -c \
        "exec $ZENPREF actor --config $RUN_DIR/config.json --id actor-\$((SLURM_PROCID + 1)) --connect $ROUTER --secure $CERTS" &
fi

# srun passes the TERM on to its tasks: the steps end now, not SLURM's KillWait after the script.
stop_steps() {
    # shellcheck disable=SC2046 # one pid a word
    kill $(jobs -rp) 2>/dev/null || true
    wait || true
}

# The run's status is the router's. A singleton that fails before it means the run cannot
# finish (one that ends with 0 took the router's stop).
while kill -0 "$WATCHER" 2>/dev/null; do
    running=()
    for entry in "${ESSENTIAL[@]}"; do
        if kill -0 "${entry%%:*}" 2>/dev/null; then
            running+=("$entry")
            continue
        fi
        status=0
        wait "${entry%%:*}" || status=$?
        if [ "$status" -ne 0 ]; then
            echo "zenpref.sbatch: the ${entry#*:} failed (exit $status) before the run was over" >&2
            stop_steps
            exit 1
        fi
    done
    ESSENTIAL=("${running[@]}")
    sleep 2
done
status=0
wait "$WATCHER" || status=$?
# The roles end on the router's stop; whatever is left after a minute is stopped.
for ((i = 0; i < 30 && $(jobs -rp | wc -l) > 0; i++)); do sleep 2; done
stop_steps
exit "$status"
