#!/usr/bin/env bash
# A one-node Slurm cluster on this machine, for `make test-cluster` and for trying
# `launcher=submitit_slurm` without a site.
#
#   scripts/slurm-local.sh start    install what is missing (Debian/Ubuntu, as root), start, wait until idle
#   scripts/slurm-local.sh stop     stop the daemons this script started
#   scripts/slurm-local.sh status   print the node state; exit 0 if running and idle or busy
#   scripts/slurm-local.sh env      print `export SLURM_CONF=...` for the clients (sbatch, sinfo, ...)
#
# slurmctld + slurmd on the local host name (partition `debug`, CPUs = nproc, the machine's
# memory), with slurmdbd on a private MariaDB so that `sacct` answers (submitit polls it: without
# accounting it warns "Bypassing sacct error ... accounting storage is disabled" on every poll and
# cannot tell that a cancelled job has ended). munged has its own key and socket. All state,
# logs and configs are under $LWLSPI_SLURM_DIR (root: /var/lib/lwlspi-slurm; otherwise
# $XDG_RUNTIME_DIR/lwlspi-slurm or /tmp/lwlspi-slurm-$UID); as root /etc/slurm/slurm.conf
# is linked to the config there, unless the machine already has its own.
# Root is needed only to install the packages (apt-get update once, then apt-get install).
set -euo pipefail

PROG=slurm-local.sh
PACKAGES=(slurm-wlm munge slurmdbd mariadb-server)
NEEDED_BIN=(slurmctld slurmd slurmdbd sinfo sbatch sacct scontrol munged mungekey mariadbd mariadb-install-db mariadb)
CLUSTER=lwlspi
PARTITION=debug

die() { echo "$PROG: $*" >&2; exit 1; }

[ "$(uname -s)" = Linux ] || die "needs Linux (this is $(uname -s)); use launcher=submitit_local instead"

if [ "$(id -u)" = 0 ]; then ROOT=1; else ROOT=0; fi
if [ -n "${LWLSPI_SLURM_DIR:-}" ]; then STATE=$LWLSPI_SLURM_DIR
elif [ "$ROOT" = 1 ]; then STATE=/var/lib/lwlspi-slurm
elif [ -n "${XDG_RUNTIME_DIR:-}" ] && [ -w "${XDG_RUNTIME_DIR}" ]; then STATE=$XDG_RUNTIME_DIR/lwlspi-slurm
else STATE=/tmp/lwlspi-slurm-$(id -u); fi
ETC=$STATE/etc RUN=$STATE/run LOG=$STATE/log
CONF=$ETC/slurm.conf
USER_NAME=$(id -un)
HOST=$(hostname -s)
# ports: slurmctld, slurmd, slurmdbd, MariaDB (override if taken)
PORT_CTLD=${LWLSPI_SLURM_PORT_CTLD:-6817}
PORT_D=${LWLSPI_SLURM_PORT_D:-6818}
PORT_DBD=${LWLSPI_SLURM_PORT_DBD:-6819}
PORT_DB=${LWLSPI_SLURM_PORT_DB:-6829}
MUNGE_SOCKET=$RUN/munge.socket
DB_SOCKET=$RUN/mariadb.sock
export SLURM_CONF=$CONF
export PATH=$PATH:/usr/sbin:/sbin

missing_bins() {
    local b out=()
    for b in "${NEEDED_BIN[@]}"; do command -v "$b" >/dev/null 2>&1 || out+=("$b"); done
    echo "${out[*]:-}"
}

install_packages() {
    local missing
    missing=$(missing_bins)
    [ -z "$missing" ] && return 0
    [ "$ROOT" = 1 ] || die "not installed: $missing; installing needs root: run 'sudo $0 start' once (or apt-get install ${PACKAGES[*]})"
    command -v apt-get >/dev/null 2>&1 || die "not installed: $missing, and there is no apt-get: install ${PACKAGES[*]} (Slurm, MUNGE, slurmdbd, MariaDB) by hand"
    mkdir -p "$LOG"
    local log=$LOG/apt.log
    echo "$PROG: installing ${PACKAGES[*]} (apt-get, log: $log)"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -q >"$log" 2>&1 \
        || die "apt-get update failed (see $log: $(tail -n 1 "$log"))"
    apt-get install -y -q --no-install-recommends "${PACKAGES[@]}" >>"$log" 2>&1 \
        || die "apt-get install ${PACKAGES[*]} failed (see $log: $(tail -n 1 "$log"))"
    missing=$(missing_bins)
    [ -z "$missing" ] || die "still missing after apt-get install: $missing (see $log)"
}

# The pid in FILE if that process is alive.
alive() { local f=$1 pid; [ -s "$f" ] || return 1; pid=$(cat "$f"); kill -0 "$pid" 2>/dev/null && echo "$pid"; }

wait_for() {  # wait_for SECONDS DESCRIPTION COMMAND...
    local t=$1 what=$2; shift 2
    local end=$((SECONDS + t))
    until "$@" >/dev/null 2>&1; do
        [ $SECONDS -lt $end ] || return 1
        sleep 0.2
    done
}

# nproc, not capped by OMP_NUM_THREADS (which GNU nproc honours, and the Makefile sets to 1)
ncpus() { env -u OMP_NUM_THREADS -u OMP_THREAD_LIMIT nproc; }

memory_mb() {
    local m
    m=$(slurmd -C 2>/dev/null | sed -n 's/.*RealMemory=\([0-9]*\).*/\1/p')
    [ -n "$m" ] || m=$(( $(awk '/^MemTotal:/ {print $2}' /proc/meminfo) / 1024 ))
    echo "$m"
}

write_configs() {
    mkdir -p "$ETC" "$RUN" "$LOG" "$STATE/spool/ctld" "$STATE/spool/d" "$STATE/munge"
    chmod 700 "$STATE/munge"
    local new=$ETC/slurm.conf.new
    cat >"$new" <<EOF
# Written by scripts/slurm-local.sh: a one-node test cluster. Regenerated on every start.
ClusterName=$CLUSTER
SlurmctldHost=$HOST
SlurmUser=$USER_NAME
SlurmdUser=$USER_NAME
SlurmctldPort=$PORT_CTLD
SlurmdPort=$PORT_D
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$MUNGE_SOCKET
StateSaveLocation=$STATE/spool/ctld
SlurmdSpoolDir=$STATE/spool/d
SlurmctldPidFile=$RUN/slurmctld.pid
SlurmdPidFile=$RUN/slurmd.pid
SlurmctldLogFile=$LOG/slurmctld.log
SlurmdLogFile=$LOG/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
SchedulerType=sched/backfill
ReturnToService=2
SlurmdParameters=config_overrides
MpiDefault=none
# accounting through slurmdbd, so that sacct (which submitit polls) answers
AccountingStorageType=accounting_storage/slurmdbd
AccountingStorageHost=localhost
AccountingStoragePort=$PORT_DBD
# for slurmdbd connections this is the MUNGE socket (AuthInfo is not used for them)
AccountingStoragePass=$MUNGE_SOCKET
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/none
# quick turnaround for tests
MinJobAge=30
KillWait=5
InactiveLimit=0
SlurmctldTimeout=30
SlurmdTimeout=30
NodeName=$HOST NodeAddr=127.0.0.1 CPUs=$(ncpus) RealMemory=$(memory_mb) State=UNKNOWN
PartitionName=$PARTITION Nodes=$HOST Default=YES MaxTime=INFINITE State=UP
EOF
    cat >"$ETC/slurmdbd.conf.new" <<EOF
# Written by scripts/slurm-local.sh
AuthType=auth/munge
AuthInfo=socket=$MUNGE_SOCKET
DbdHost=localhost
DbdPort=$PORT_DBD
SlurmUser=$USER_NAME
PidFile=$RUN/slurmdbd.pid
LogFile=$LOG/slurmdbd.log
StorageType=accounting_storage/mysql
StorageHost=127.0.0.1
StoragePort=$PORT_DB
StorageUser=slurm
StoragePass=$(cat "$STATE/db/.password")
StorageLoc=slurm_acct_db
EOF
    chmod 600 "$ETC/slurmdbd.conf.new"
    local f changed=0
    for f in slurm.conf slurmdbd.conf; do
        if cmp -s "$ETC/$f.new" "$ETC/$f"; then rm "$ETC/$f.new"; else mv "$ETC/$f.new" "$ETC/$f"; changed=1; fi
    done
    if [ "$ROOT" = 1 ] && [ -d /etc/slurm ] && [ ! -e /etc/slurm/slurm.conf ] || \
       [ "$(readlink /etc/slurm/slurm.conf 2>/dev/null)" = "$CONF" ]; then
        ln -sfn "$CONF" /etc/slurm/slurm.conf 2>/dev/null || true
    fi
    echo $changed
}

start_munge() {
    alive "$RUN/munged.pid" >/dev/null && return 0
    [ -s "$STATE/munge/munge.key" ] || mungekey --create --keyfile="$STATE/munge/munge.key" >/dev/null 2>&1 \
        || { dd if=/dev/urandom of="$STATE/munge/munge.key" bs=1024 count=1 status=none; }
    chmod 600 "$STATE/munge/munge.key"
    munged --force --key-file="$STATE/munge/munge.key" --socket="$MUNGE_SOCKET" \
        --pid-file="$RUN/munged.pid" --log-file="$LOG/munged.log" --seed-file="$STATE/munge/munged.seed" \
        >>"$LOG/munged.log" 2>&1 || die "munged did not start (see $LOG/munged.log: $(tail -n 1 "$LOG/munged.log"))"
    wait_for 10 munged test -S "$MUNGE_SOCKET" || die "munged did not open $MUNGE_SOCKET (see $LOG/munged.log)"
}

db() { mariadb --no-defaults --socket="$DB_SOCKET" -u "$USER_NAME" "$@"; }  # unix_socket: the OS user

start_db() {
    mkdir -p "$STATE/db"
    if [ ! -s "$STATE/db/.password" ]; then
        (umask 077; head -c 18 /dev/urandom | base64 | tr -d '/+=' >"$STATE/db/.password")
    fi
    alive "$RUN/mariadb.pid" >/dev/null && return 0
    if [ ! -d "$STATE/db/data/mysql" ]; then
        rm -rf "$STATE/db/data"
        mariadb-install-db --no-defaults --datadir="$STATE/db/data" --user="$USER_NAME" \
            --auth-root-authentication-method=socket --skip-test-db >"$LOG/mariadb-install.log" 2>&1 \
            || die "mariadb-install-db failed (see $LOG/mariadb-install.log)"
    fi
    mariadbd --no-defaults --datadir="$STATE/db/data" --socket="$DB_SOCKET" --port="$PORT_DB" \
        --bind-address=127.0.0.1 --skip-name-resolve --pid-file="$RUN/mariadb.pid" \
        --log-error="$LOG/mariadb.log" --user="$USER_NAME" --innodb-buffer-pool-size=32M \
        --performance-schema=OFF --skip-log-bin >/dev/null 2>&1 &
    wait_for 30 mariadb db -e 'SELECT 1' || die "MariaDB did not start (see $LOG/mariadb.log: $(tail -n 1 "$LOG/mariadb.log"))"
    local pw; pw=$(cat "$STATE/db/.password")
    db -e "CREATE USER IF NOT EXISTS 'slurm'@'127.0.0.1' IDENTIFIED BY '$pw';
           ALTER USER 'slurm'@'127.0.0.1' IDENTIFIED BY '$pw';
           GRANT ALL ON slurm_acct_db.* TO 'slurm'@'127.0.0.1';" \
        || die "could not create the slurm database user (see $LOG/mariadb.log)"
}

start_daemon() {  # start_daemon NAME PIDFILE COMMAND...
    local name=$1 pidfile=$2; shift 2
    alive "$pidfile" >/dev/null && return 0
    "$@" >>"$LOG/$name.log" 2>&1 || die "$name did not start (see $LOG/$name.log: $(tail -n 1 "$LOG/$name.log"))"
    wait_for 15 "$name" alive "$pidfile" || die "$name exited at start (see $LOG/$name.log: $(tail -n 1 "$LOG/$name.log"))"
}

node_state() { sinfo -h -N -n "$HOST" -p "$PARTITION" -o %T 2>/dev/null | head -n 1; }
node_ready() { case "$(node_state)" in idle|mixed|allocated|completing) return 0;; *) return 1;; esac; }

stop_pidfile() {  # stop_pidfile NAME PIDFILE: SIGTERM the process, then SIGKILL after 15 s
    local name=$1 pidfile=$2 pid
    pid=$(alive "$pidfile") || { rm -f "$pidfile"; return 0; }
    kill "$pid" 2>/dev/null || true
    local end=$((SECONDS + 15))
    while kill -0 "$pid" 2>/dev/null; do
        if [ $SECONDS -ge $end ]; then kill -9 "$pid" 2>/dev/null || true; sleep 0.2; break; fi
        sleep 0.1
    done
    rm -f "$pidfile"
}

cmd_stop() {
    stop_pidfile slurmd "$RUN/slurmd.pid"
    stop_pidfile slurmctld "$RUN/slurmctld.pid"
    stop_pidfile slurmdbd "$RUN/slurmdbd.pid"
    stop_pidfile mariadb "$RUN/mariadb.pid"
    stop_pidfile munged "$RUN/munged.pid"
    echo "$PROG: stopped"
}

all_alive() {
    local f
    for f in munged mariadb slurmdbd slurmctld slurmd; do alive "$RUN/$f.pid" >/dev/null || return 1; done
}

any_alive() {
    local f
    for f in munged mariadb slurmdbd slurmctld slurmd; do alive "$RUN/$f.pid" >/dev/null && return 0; done
    return 1
}

cmd_start() {
    install_packages
    mkdir -p "$STATE/db"
    [ -s "$STATE/db/.password" ] || (umask 077; head -c 18 /dev/urandom | base64 | tr -d '/+=' >"$STATE/db/.password")
    local changed
    changed=$(write_configs)
    if [ "$changed" = 1 ] && any_alive; then
        echo "$PROG: the config changed: restarting"
        cmd_stop >/dev/null
    fi
    start_munge
    start_db
    start_daemon slurmdbd "$RUN/slurmdbd.pid" slurmdbd
    wait_for 30 slurmdbd sacctmgr -n -i list cluster \
        || die "slurmdbd does not answer (see $LOG/slurmdbd.log: $(tail -n 1 "$LOG/slurmdbd.log"))"
    if ! sacctmgr -n -P list cluster format=cluster 2>/dev/null | grep -qx "$CLUSTER"; then
        sacctmgr -i add cluster "$CLUSTER" >/dev/null || die "sacctmgr add cluster $CLUSTER failed (see $LOG/slurmdbd.log)"
    fi
    start_daemon slurmctld "$RUN/slurmctld.pid" slurmctld
    start_daemon slurmd "$RUN/slurmd.pid" slurmd -N "$HOST"
    if ! wait_for 60 node node_ready; then
        scontrol update nodename="$HOST" state=resume >/dev/null 2>&1 || true
        wait_for 20 node node_ready || die "node $HOST is '$(node_state)', not idle (see $LOG/slurmctld.log and $LOG/slurmd.log)"
    fi
    wait_for 30 sacct sacct -n -X -S now \
        || die "sacct does not answer (see $LOG/slurmctld.log and $LOG/slurmdbd.log)"
    echo "$PROG: running: node $HOST $(node_state), partition $PARTITION, $(ncpus) CPUs; SLURM_CONF=$CONF"
}

cmd_status() {
    local f state
    for f in munged mariadb slurmdbd slurmctld slurmd; do
        if alive "$RUN/$f.pid" >/dev/null; then echo "$f: running (pid $(cat "$RUN/$f.pid"))"; else echo "$f: stopped"; fi
    done
    if all_alive && node_ready; then
        echo "node $HOST: $(node_state) (partition $PARTITION; SLURM_CONF=$CONF)"
        return 0
    fi
    state=$(node_state || true)
    echo "$PROG: not running${state:+ (node $HOST: $state)}: run '$0 start'"
    return 3
}

case "${1:-}" in
    start) cmd_start ;;
    stop) cmd_stop ;;
    status) cmd_status ;;
    env) echo "export SLURM_CONF=$CONF" ;;
    *) die "usage: $0 start|stop|status|env" ;;
esac
