#!/usr/bin/env bash
# A throw-away single-node Slurm cluster on this machine, for the Slurm executor's tests.
#
#   scripts/slurm-test-cluster.sh start DIR   # prints the lines to eval (SLURM_CONF, XSLIDER_TEST_SLURM)
#   scripts/slurm-test-cluster.sh stop DIR    # cancels every job, stops slurmd and slurmctld, then munged, by pid
#
# Debian's slurm-wlm and munge, run without systemd as root: state, spool, logs and pid files
# live under DIR (wiped on start, so job ids restart at 1); the node advertises 8 CPUs so that
# jobs run side by side; nothing enforces CPU or memory limits (no cgroups here). An afterok
# dependent of a failed job is cancelled, not left pending (kill_invalid_depend). Job credentials
# expire after 10 s instead of 120 s: a requeued job (preemption, the time limit's warning)
# waits that long before it may start again, and a test should not wait two minutes.
set -euo pipefail
action=${1:?usage: slurm-test-cluster.sh start|stop DIR}
dir=${2:?usage: slurm-test-cluster.sh start|stop DIR}

case "$action" in
start)
    rm -rf "$dir"
    mkdir -p "$dir"/{state,spool,log}
    dir=$(cd "$dir" && pwd)
    # munge: a key if the package made none, a run directory, the daemon as the munge user.
    [ -f /etc/munge/munge.key ] || mungekey --create >/dev/null
    mkdir -p /run/munge && chown munge:munge /run/munge && chmod 0755 /run/munge
    if ! munge -n 2>/dev/null | unmunge >/dev/null 2>&1; then
        runuser -u munge -- /usr/sbin/munged
        for _ in $(seq 1 50); do munge -n 2>/dev/null | unmunge >/dev/null 2>&1 && break; sleep 0.1; done
    fi
    cat >"$dir/slurm.conf" <<CONF
ClusterName=xslider-ci
SlurmctldHost=localhost
SlurmUser=root
AuthType=auth/munge
AuthInfo=cred_expire=10
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SchedulerType=sched/backfill
SchedulerParameters=batch_sched_delay=0,sched_min_interval=0,bf_interval=1
DependencyParameters=kill_invalid_depend
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SlurmdParameters=config_overrides
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/filetxt
JobCompLoc=$dir/log/jobcomp.txt
MinJobAge=86400
MaxArraySize=1001
MailProg=/bin/true
ReturnToService=2
InactiveLimit=0
KillWait=5
Waittime=0
NodeName=localhost NodeAddr=127.0.0.1 CPUs=8 RealMemory=16000 State=UNKNOWN
PartitionName=debug Nodes=localhost Default=YES MaxTime=INFINITE State=UP
CONF
    export SLURM_CONF="$dir/slurm.conf"
    slurmctld
    for _ in $(seq 1 100); do scontrol ping 2>/dev/null | grep -q "is UP" && break; sleep 0.1; done
    slurmd -N localhost
    for _ in $(seq 1 100); do
        [ "$(sinfo -h -n localhost -o %T 2>/dev/null)" = idle ] && break
        sleep 0.1
    done
    [ "$(sinfo -h -n localhost -o %T)" = idle ] || { cat "$dir/log/"*.log >&2; exit 1; }
    echo "export SLURM_CONF=$dir/slurm.conf"
    echo "export XSLIDER_TEST_SLURM=1"
    ;;
stop)
    [ -f "$dir/slurm.conf" ] || exit 0
    export SLURM_CONF="$dir/slurm.conf"
    scancel --full --quiet --user "$(id -un)" 2>/dev/null || true
    for daemon in slurmd slurmctld; do
        [ -f "$dir/$daemon.pid" ] || continue
        pid=$(cat "$dir/$daemon.pid")
        kill -TERM "$pid" 2>/dev/null || continue
        for _ in $(seq 1 100); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
        kill -KILL "$pid" 2>/dev/null || true
    done
    if [ -f /run/munge/munged.pid ]; then
        kill -TERM "$(cat /run/munge/munged.pid)" 2>/dev/null || true
    fi
    ;;
*)
    echo "usage: slurm-test-cluster.sh start|stop DIR" >&2
    exit 2
    ;;
esac
