#!/usr/bin/env bash
#! A private single-node Slurm cluster for tests and trials: munged, slurmctld and slurmd from Debian's
#! packages, configured and started in one state folder, without touching /etc or system services.
# Usage: deploy/slurm/cluster.sh start STATE_DIR   -> prints `export SLURM_CONF=...` (source it or eval it)
#        deploy/slurm/cluster.sh stop  STATE_DIR   -> stops the daemons it started (jobs are cancelled)
#        deploy/slurm/cluster.sh env   STATE_DIR   -> prints the SLURM_CONF line again
# Runs as root (slurmd starts jobs as their user). Needs: munge slurmctld slurmd slurm-client
# (scripts/setup.sh installs them). Ports: a free pair chosen at start (override with SLURM_PORT).
set -euo pipefail
cmd="${1:-}"; state="${2:-}"
if [ -z "$cmd" ] || [ -z "$state" ]; then
  sed -n 's/^# \{0,1\}//p' "$0" | sed -n '1,8p' >&2
  exit 64
fi
# Debian puts the daemons in /usr/sbin, which not every user's PATH has: look there by absolute path
# first, then in PATH.
find_bin() {
  local d
  for d in /usr/sbin /sbin /usr/bin /bin; do
    if [ -x "$d/$1" ]; then echo "$d/$1"; return 0; fi
  done
  command -v "$1" 2>/dev/null && return 0
  echo "cluster.sh: $1 not found (looked in /usr/sbin, /sbin, /usr/bin, /bin and PATH): run scripts/setup.sh" >&2
  return 69
}
MUNGED="$(find_bin munged)"
SLURMCTLD="$(find_bin slurmctld)"
SLURMD="$(find_bin slurmd)"
SINFO="$(find_bin sinfo)"
mkdir -p "$state"
state="$(cd "$state" && pwd)"
conf="$state/slurm.conf"

stop_pid() {  # pidfile name
  local f="$state/$1"
  [ -f "$f" ] || return 0
  local p; p="$(cat "$f" 2>/dev/null || true)"
  if [ -n "$p" ] && kill -0 "$p" 2>/dev/null; then
    kill "$p" 2>/dev/null || true
    for _ in $(seq 50); do kill -0 "$p" 2>/dev/null || break; sleep 0.1; done
    kill -9 "$p" 2>/dev/null || true
  fi
  rm -f "$f"
}

case "$cmd" in
start)
  [ "$(id -u)" -eq 0 ] || { echo "cluster.sh: start needs root (slurmd runs jobs as their user)" >&2; exit 77; }
  if [ -f "$state/slurmctld.pid" ] && kill -0 "$(cat "$state/slurmctld.pid")" 2>/dev/null; then
    echo "cluster.sh: a cluster already runs in $state" >&2; exit 73
  fi
  mkdir -p "$state/ctld" "$state/spool" "$state/munge"
  chmod 700 "$state/munge"
  [ -f "$state/munge/munge.key" ] || { mungekey --create --keyfile="$state/munge/munge.key" 2>/dev/null \
    || dd if=/dev/urandom of="$state/munge/munge.key" bs=1024 count=1 status=none; }
  chmod 600 "$state/munge/munge.key"
  "$MUNGED" --force --socket="$state/munge/munge.sock" --key-file="$state/munge/munge.key" \
    --pid-file="$state/munged.pid" --log-file="$state/munged.log" --seed-file="$state/munge/seed"
  # Both sockets held while the second is chosen: closed first, the kernel may hand out the same
  # port twice (slurmctld then "talks with itself" and slurmd cannot bind).
  port="${SLURM_PORT:-$(python3 -c 'import socket
s=socket.socket(); s.bind(("127.0.0.1",0)); t=socket.socket(); t.bind(("127.0.0.1",0))
print(s.getsockname()[1], t.getsockname()[1]); s.close(); t.close()')}"
  read -r ctld_port d_port <<<"$port"
  d_port="${d_port:-$((ctld_port + 1))}"
  host="$(hostname -s)"
  node="$("$SLURMD" -C | head -n 1 | sed 's/^NodeName=[^ ]* //')"
  cat >"$conf" <<CONF
# Written by deploy/slurm/cluster.sh: a single-node test cluster in $state.
ClusterName=geoloc
SlurmctldHost=$host(127.0.0.1)
SlurmctldPort=$ctld_port
SlurmdPort=$d_port
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$state/munge/munge.sock
SlurmUser=root
SlurmdUser=root
StateSaveLocation=$state/ctld
SlurmdSpoolDir=$state/spool
SlurmctldPidFile=$state/slurmctld.pid
SlurmdPidFile=$state/slurmd.pid
SlurmctldLogFile=$state/slurmctld.log
SlurmdLogFile=$state/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
SwitchType=switch/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
ReturnToService=2
JobRequeue=1
KillWait=10
MinJobAge=3600
SlurmdTimeout=60
NodeName=$host NodeAddr=127.0.0.1 $node State=UNKNOWN
PartitionName=build Nodes=$host Default=YES MaxTime=INFINITE State=UP
CONF
  # Nothing here uses cgroups (proctrack/linuxproc, task/none), but slurmd 22.05 always loads a cgroup
  # plugin, and the automatic choice fails where /sys/fs/cgroup is not mounted (chroots, some
  # containers); the v1 plugin loads with or without it (tested both ways).
  echo "CgroupPlugin=cgroup/v1" >"$state/cgroup.conf"
  export SLURM_CONF="$conf"
  "$SLURMCTLD" -f "$conf"
  "$SLURMD" -f "$conf"
  for _ in $(seq 100); do
    if "$SINFO" -h -o '%T' 2>/dev/null | grep -qE '^(idle|mixed|allocated)'; then
      echo "export SLURM_CONF=$conf"
      exit 0
    fi
    sleep 0.2
  done
  echo "cluster.sh: the node did not come up in 20 s; logs in $state/*.log" >&2
  tail -n 20 "$state/slurmctld.log" "$state/slurmd.log" >&2 || true
  exit 70
  ;;
stop)
  if [ -f "$conf" ]; then
    SLURM_CONF="$conf" scancel --quiet --user="$(id -un)" 2>/dev/null || true
  fi
  stop_pid slurmd.pid
  stop_pid slurmctld.pid
  stop_pid munged.pid
  ;;
env)
  [ -f "$conf" ] || { echo "cluster.sh: no cluster config in $state" >&2; exit 66; }
  echo "export SLURM_CONF=$conf"
  ;;
*)
  echo "cluster.sh: unknown command '$cmd' (start | stop | env)" >&2; exit 64 ;;
esac
