#!/bin/bash
# A zenpref run on a SLURM allocation: router, learner, reward service, oracle and the
# evaluator on the first node; one actor per task on the other nodes.
#   zenpref certs certs --host "$(hostname)" --actors 8   # on a shared filesystem, readable by you only
#   zenpref config --preset quadruped-walk --method ours > config.json
#   sbatch --nodes=3 --ntasks-per-node=4 deploy/slurm/zenpref.sbatch config.json
# Secure profile by default (CERTS, default ./certs): mutual TLS, passwords, access control.
# Each actor is its own identity: the evaluator actor-0, task i of the actor step actor-(i+1);
# the router lets actor-i publish on traj/actor-i only. Make one per task beyond the first
# four (--actors = SLURM_NTASKS - 4) or add them with `zenpref certs add-actor actor-N certs`.
#SBATCH --job-name=zenpref
#SBATCH --time=24:00:00
set -euo pipefail
CONFIG=${1:?usage: sbatch deploy/slurm/zenpref.sbatch CONFIG.json}
RUN_DIR=${RUN_DIR:-runs/slurm-$SLURM_JOB_ID}
ZENPREF=${ZENPREF:-.venv/bin/zenpref}
CERTS=${CERTS:-certs}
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
ROUTER="tls/$HEAD:7447"

# The singleton roles share the head node (one srun step each, one task).
srun --nodes=1 --ntasks=1 -w "$HEAD" "$ZENPREF" router --listen tls/0.0.0.0:7447 --secure "$CERTS" &
sleep 5
for role in learner oracle; do
    srun --nodes=1 --ntasks=1 -w "$HEAD" "$ZENPREF" "$role" --config "$RUN_DIR/config.json" \
        --run-dir "$RUN_DIR" --connect "$ROUTER" --secure "$CERTS" &
done
srun --nodes=1 --ntasks=1 -w "$HEAD" "$ZENPREF" reward --config "$RUN_DIR/config.json" \
    --run-dir "$RUN_DIR" --connect "$ROUTER" --secure "$CERTS" &
srun --nodes=1 --ntasks=1 -w "$HEAD" "$ZENPREF" actor --config "$RUN_DIR/config.json" \
    --id actor-0 --eval --run-dir "$RUN_DIR" --connect "$ROUTER" --secure "$CERTS" &
# Every other task is an actor; each fetches nothing but the config it was given.
ACTORS=$((SLURM_NTASKS - 5))
if [ "$ACTORS" -gt 0 ]; then
    srun --ntasks="$ACTORS" --exclude="$HEAD" bash -c \
        "exec $ZENPREF actor --config $RUN_DIR/config.json --id actor-\$((SLURM_PROCID + 1)) --connect $ROUTER --secure $CERTS" &
fi
wait
