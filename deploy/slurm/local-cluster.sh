#!/usr/bin/env bash
# A one-node SLURM cluster on this machine: enough to run deploy/slurm/zenpref.sbatch and
# `zenpref sweep --slurm` for real (the tests start it). Debian's slurmctld, slurmd,
# slurm-client and munge; no systemd, no cgroups, no accounting database.
#   deploy/slurm/local-cluster.sh start [DIR]   # idempotent; then: export SLURM_CONF=DIR/slurm.conf
#   deploy/slurm/local-cluster.sh stop [DIR]    # by pid file: what start started, nothing else
#   deploy/slurm/local-cluster.sh status [DIR]
# DIR (default $ZENPREF_SLURM_DIR or /tmp/zenpref-slurm) holds slurm.conf, state, logs, pid files.
# The daemons run as root (SlurmUser=root): the script re-runs itself under sudo when it must.
set -euo pipefail
ACTION=${1:-}
DIR=${2:-${ZENPREF_SLURM_DIR:-/tmp/zenpref-slurm}}
DEBS="slurmctld slurmd slurm-client munge"
START_WAIT_S=${START_WAIT_S:-60}

usage() {
    echo "usage: $0 start|stop|status [DIR]" >&2
    exit 2
}
[[ $ACTION =~ ^(start|stop|status)$ ]] || usage
if [ "$(id -u)" -ne 0 ]; then
    command -v sudo >/dev/null || {
        echo "local-cluster.sh: the daemons run as root; run this as root or install sudo" >&2
        exit 1
    }
    exec sudo --preserve-env=ZENPREF_SLURM_DIR,START_WAIT_S "$0" "$ACTION" "$DIR"
fi
export SLURM_CONF=$DIR/slurm.conf

alive() { # pid file -> is that process running?
    [ -f "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null
}

ensure_debs() {
    local missing=() pkg
    for pkg in $DEBS; do
        dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
    done
    [ ${#missing[@]} -eq 0 ] && return
    command -v apt-get >/dev/null || {
        echo "local-cluster.sh: no apt-get to install ${missing[*]}" >&2
        exit 1
    }
    echo "local-cluster.sh: installing ${missing[*]}" >&2
    # Packages' own start scripts are refused in containers; this script starts what it needs.
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null 2>&1 ||
        {
            apt-get update -qq
            DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
        }
}

start_munge() {
    # A munged that answers is used as it is (the system's, or one an earlier start left).
    if munge -n </dev/null 2>/dev/null | unmunge >/dev/null 2>&1; then
        return
    fi
    install -d -o munge -g munge -m 0755 /run/munge
    runuser -u munge -- /usr/sbin/munged
    cp /run/munge/munged.pid "$DIR/munged.pid" # started here, so stopped here
}

write_conf() {
    local node cpus memory
    node=$(hostname -s)
    cpus=$(slurmd -C | sed -n 's/.*CPUs=\([0-9]*\).*/\1/p' | head -n 1)
    memory=$(slurmd -C | sed -n 's/.*RealMemory=\([0-9]*\).*/\1/p' | head -n 1)
    # Just under what slurmd measures: a node that reports less memory than configured is drained.
    memory=$((memory * 95 / 100))
    mkdir -p "$DIR/state" "$DIR/spool"
    cat >"$DIR/slurm.conf" <<EOF
# Written by deploy/slurm/local-cluster.sh: one node, no cgroups, no accounting.
ClusterName=zenpref-local
SlurmctldHost=$node(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
MpiDefault=none
MailProg=/bin/true
# Without it a job asking for more CPUs than exist waits forever (Reason=PartitionConfig).
EnforcePartLimits=ALL
ReturnToService=2
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool
SlurmctldPidFile=$DIR/slurmctld.pid
SlurmdPidFile=$DIR/slurmd.pid
SlurmctldLogFile=$DIR/slurmctld.log
SlurmdLogFile=$DIR/slurmd.log
NodeName=$node NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$memory State=UNKNOWN
PartitionName=local Nodes=ALL Default=YES MaxTime=INFINITE State=UP
EOF
}

wait_idle() {
    local deadline=$((SECONDS + START_WAIT_S)) state
    while [ $SECONDS -lt $deadline ]; do
        state=$(sinfo -h -N -o %t 2>/dev/null | head -n 1 || true)
        case "$state" in idle* | mix* | alloc*) return ;; esac
        sleep 0.5
    done
    echo "local-cluster.sh: the node is not up after ${START_WAIT_S}s (state '$state'); see $DIR/*.log" >&2
    exit 1
}

case "$ACTION" in
    start)
        mkdir -p "$DIR"
        ensure_debs
        start_munge
        if ! alive "$DIR/slurmctld.pid" || ! alive "$DIR/slurmd.pid"; then
            write_conf
            alive "$DIR/slurmctld.pid" || slurmctld -f "$SLURM_CONF"
            alive "$DIR/slurmd.pid" || slurmd -f "$SLURM_CONF"
        fi
        wait_idle
        # zenpref.sbatch reaches its router by node name (and its certificate names it).
        getent hosts "$(hostname -s)" >/dev/null ||
            echo "local-cluster.sh: $(hostname -s) does not resolve; add '127.0.0.1 $(hostname -s)' to /etc/hosts" >&2
        echo "export SLURM_CONF=$SLURM_CONF"
        ;;
    stop)
        for daemon in slurmd slurmctld munged; do
            if alive "$DIR/$daemon.pid"; then
                pid=$(cat "$DIR/$daemon.pid")
                kill "$pid"
                while kill -0 "$pid" 2>/dev/null; do sleep 0.1; done
            fi
            rm -f "$DIR/$daemon.pid"
        done
        ;;
    status)
        for daemon in munged slurmctld slurmd; do
            if alive "$DIR/$daemon.pid"; then echo "$daemon running (pid $(cat "$DIR/$daemon.pid"))"; else echo "$daemon not started here"; fi
        done
        sinfo 2>/dev/null || true
        ;;
esac
