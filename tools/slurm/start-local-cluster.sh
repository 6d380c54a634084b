#!/usr/bin/env bash
# Starts a single-node Slurm cluster on this host (slurmctld and slurmd, munge for
# authentication), for faceflow's Slurm executor tests. Idempotent: installs what is
# missing (Debian's slurm-wlm and munge), writes /etc/slurm/slurm.conf, starts the
# daemons that are not running, and returns once `sbatch --array` works. Needs root.
# Works on a freshly booted machine (no systemd needed; daemons run in the background).
#
# It refuses to replace a slurm.conf it did not write (a real cluster's), unless
# FACEFLOW_SLURM_CONF_FORCE=1.
set -euo pipefail

log() { echo "start-local-cluster: $*"; }
die() { echo "start-local-cluster: error: $*" >&2; exit 1; }

if [ "$(id -u)" != 0 ]; then
  command -v sudo >/dev/null || die "needs root (installs packages and starts daemons)"
  exec sudo -E "$0" "$@"
fi

if ! command -v slurmctld >/dev/null || ! command -v slurmd >/dev/null || ! command -v sbatch >/dev/null \
   || ! command -v munged >/dev/null; then
  log "installing slurm-wlm and munge"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends slurm-wlm munge >/dev/null
fi

host=$(hostname -s)
cpus=$(nproc)
[ "$cpus" -gt 2 ] && cpus=2
# A bit under the machine's memory, or slurmd declares the node invalid.
mem=$(awk '/^MemTotal:/ { printf "%d", $2 / 1024 * 0.9 }' /proc/meminfo)

# munge: a key (Debian's postinst makes one; a bare machine may not have it), its run
# folder, then the daemon as the munge user.
install -d -o munge -g munge -m 0700 /etc/munge /var/lib/munge /var/log/munge
install -d -o munge -g munge -m 0755 /run/munge
if [ ! -s /etc/munge/munge.key ]; then
  log "creating a munge key"
  dd if=/dev/urandom of=/etc/munge/munge.key bs=128 count=1 status=none
fi
chown munge:munge /etc/munge/munge.key
chmod 0400 /etc/munge/munge.key
if ! munge -n 2>/dev/null | unmunge >/dev/null 2>&1; then
  log "starting munged"
  rm -f /run/munge/munged.pid
  runuser -u munge -- /usr/sbin/munged
  for _ in $(seq 50); do munge -n 2>/dev/null | unmunge >/dev/null 2>&1 && break; sleep 0.1; done
  munge -n | unmunge >/dev/null || die "munged does not answer"
fi

conf=/etc/slurm/slurm.conf
want_conf=$(cat <<CONF
# Written by faceflow's tools/slurm/start-local-cluster.sh: one node, this host.
ClusterName=faceflow-local
SlurmctldHost=${host}(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldPidFile=/run/slurmctld.pid
SlurmdPidFile=/run/slurmd.pid
SlurmctldLogFile=/var/log/slurm/slurmctld.log
SlurmdLogFile=/var/log/slurm/slurmd.log
SlurmctldPort=6817
SlurmdPort=6818
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
SwitchType=switch/none
SchedulerType=sched/backfill
# Start jobs at once (the default lets a batch job wait up to 3 s): the tests submit
# short arrays one after another.
SchedulerParameters=batch_sched_delay=0
# Tasks run at the nice value of the process that submitted them (`nice faceflow run`).
PropagatePrioProcess=1
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
DefMemPerCPU=1024
SlurmdParameters=config_overrides
ReturnToService=2
MaxArraySize=1001
MinJobAge=300
InactiveLimit=0
KillWait=5
Waittime=0
SlurmctldTimeout=30
SlurmdTimeout=60
NodeName=${host} NodeAddr=127.0.0.1 CPUs=${cpus} RealMemory=${mem} State=UNKNOWN
PartitionName=debug Nodes=${host} Default=YES MaxTime=INFINITE State=UP
CONF
)
changed=0
if [ -f "$conf" ] && ! head -n1 "$conf" | grep -q "start-local-cluster.sh" && [ "${FACEFLOW_SLURM_CONF_FORCE:-}" != 1 ]; then
  # Never overwrite a real cluster's configuration.
  die "$conf exists and was not written by this script; set FACEFLOW_SLURM_CONF_FORCE=1 to replace it"
fi
if [ ! -f "$conf" ] || [ "$(cat "$conf")" != "$want_conf" ]; then
  log "writing $conf (node $host, $cpus CPUs, ${mem} MB)"
  install -d /etc/slurm
  printf '%s\n' "$want_conf" > "$conf"
  changed=1
fi
install -d /var/spool/slurmctld /var/spool/slurmd /var/log/slurm

running() { [ -f "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null; }

if [ "$changed" = 1 ]; then
  # A running daemon keeps the old configuration: restart both.
  for pidf in /run/slurmd.pid /run/slurmctld.pid; do
    if running "$pidf"; then kill "$(cat "$pidf")" || true; fi
  done
  for _ in $(seq 50); do running /run/slurmctld.pid || running /run/slurmd.pid || break; sleep 0.1; done
fi
if ! running /run/slurmctld.pid; then
  log "starting slurmctld"
  /usr/sbin/slurmctld
fi
if ! running /run/slurmd.pid; then
  log "starting slurmd"
  /usr/sbin/slurmd -N "$host"
fi

# Wait for the node to come up; a node left DOWN or DRAINED by an earlier run is resumed.
ok=0
for i in $(seq 150); do
  state=$(sinfo --noheader --nodes="$host" --format=%T 2>/dev/null | head -n1 || true)
  case "$state" in
    idle|mixed|allocated|completing) ok=1; break ;;
    down*|drain*|fail*|unknown*)
      [ $((i % 10)) = 0 ] && scontrol update NodeName="$host" State=RESUME 2>/dev/null || true ;;
  esac
  sleep 0.2
done
[ "$ok" = 1 ] || { tail -n 20 /var/log/slurm/slurmctld.log /var/log/slurm/slurmd.log >&2 || true; die "node $host is not up (state: ${state:-none})"; }

# Job arrays work: two tasks that each write a file.
probe=$(mktemp -d)
trap 'rm -rf "$probe"' EXIT
job=$(sbatch --parsable --array=0-1 --time=1 --mem=16 --output=/dev/null \
  --wrap="echo \$SLURM_ARRAY_TASK_ID > $probe/task-\$SLURM_ARRAY_TASK_ID") || die "sbatch --array failed"
for _ in $(seq 300); do
  [ -f "$probe/task-0" ] && [ -f "$probe/task-1" ] && break
  sleep 0.1
done
[ -f "$probe/task-0" ] && [ -f "$probe/task-1" ] || {
  squeue --array --states=all --jobs="$job" >&2 || true
  die "the tasks of array job $job did not run within 30 s"
}
log "Slurm is up: node $host ($cpus CPUs, ${mem} MB), job arrays work"
