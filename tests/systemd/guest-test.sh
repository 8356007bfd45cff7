#!/bin/bash
# make test-systemd: rtrate's units under the real init. Runs inside the VM that
# tools/systemd-vm boots (Debian 12 minbase, systemd 252 as PID 1, rtrate installed from
# its wheel per systemd/README.md steps 1-2, vcan0 from systemd-networkd), as root, from
# the results share /results, which also holds the units copied from systemd/, the
# VM-only drop-in vm-timeouts.conf and a simulated sensor log. One PASS or FAIL line
# per check, with its time, goes to stdout and /results/results.txt; the last line there
# is "SUMMARY pass=N fail=M". Exit status 0 only if every check passed.
set -u
RES=/results
# shellcheck source=/dev/null
. "$RES/guest.conf" # SLOWDOWN (the sensor log's pace), VENV_MB, ONLY (checks to run)
RESULTS=$RES/results.txt
: >"$RESULTS"
UNIT=rtrate@vcan0.service
PLAIN=rtrate.service
CONF=/etc/rtrate/rtrate.yaml
GOOD=/root/rtrate.yaml.good
BRAKE_RATE=0CFF6090
DIAG=18FF6190
PASSES=0
FAILS=0
STATE=/run/rtrate-test # what one check leaves for a later one (each runs in a subshell)
mkdir -p "$STATE"
export SYSTEMD_PAGER='' SYSTEMD_COLORS=0 LC_ALL=C.UTF-8 PATH=/usr/sbin:/usr/bin:/sbin:/bin

up() { cut -d' ' -f1 /proc/uptime; }
since() { awk -v a="$1" -v b="$(up)" 'BEGIN { printf "%.1f", b - a }'; }
prop() { systemctl show -p "$2" --value "$1"; }
cursor() { journalctl -n 0 --show-cursor -q | sed -n 's/^-- cursor: //p'; }
journal_since() { # cursor [journalctl args]: messages after the cursor
    local c=$1
    shift
    journalctl --no-pager -q -o cat --after-cursor="$c" "$@"
}
wait_until() { # seconds command...: poll every 0.25 s
    local deadline
    deadline=$(awk -v u="$(up)" -v s="$1" 'BEGIN { print u + s }')
    shift
    until "$@"; do
        awk -v u="$(up)" -v d="$deadline" 'BEGIN { exit !(u > d) }' && return 1
        sleep 0.25
    done
}
is_state() { [ "$(prop "$1" ActiveState)/$(prop "$1" SubState)" = "$2" ]; }
running_not() { # unit pid: active/running with a main PID other than pid
    local p
    p=$(prop "$1" MainPID)
    is_state "$1" active/running && [ "$p" != 0 ] && [ "$p" != "$2" ]
}
journal_has() { journal_since "$1" "${@:3}" | grep -qF -- "$2"; }
# journalctl -p err of this boot (no --after-cursor: systemd 252's journalctl combines a
# cursor with a priority match unreliably), and how many of its lines hold a text
err_journal() { journalctl -b --no-pager -q -o cat -u "$1" -p err; }
err_count() { err_journal "$1" | grep -cF -- "$2"; }
err_more() { [ "$(err_count "$1" "$2")" -gt "$3" ]; } # unit text n: more than n such lines
# candump -L lines "(t) vcan0 ID#DATA": BRAKE_RATE's RATE_Status is bits 32-35, the low
# nibble of byte 4 (hex digit 10 of DATA)
statuses() { # file -> "status count" per RATE_Status of BRAKE_RATE frames
    awk -v id="$BRAKE_RATE" '{ split($3, f, "#") } f[1] == id { n[substr(f[2], 10, 1)]++ }
        END { for (s in n) print s, n[s] }' "$1" | sort
}
count_id() { awk -v id="$2" '{ split($3, f, "#") } f[1] == id { n++ } END { print n + 0 }' "$1"; }
status_count() { statuses "$1" | awk -v s="$2" '$1 == s { n = $2 } END { print n + 0 }'; }
status_names() { # file -> "INITIALISING 12, INVALID_INPUT 3"
    statuses "$1" | awk 'BEGIN { split("VALID DEGRADED INVALID_INPUT INITIALISING", nm, " ") }
        { name = ($1 == "F") ? "NOT_AVAILABLE" : (($1 + 0) <= 3 ? nm[$1 + 1] : "status " $1)
          printf "%s%s %d", sep, name, $2; sep = ", " }'
}
record() { # seconds file: what vcan0 carries meanwhile
    timeout -s INT "$1" candump -L vcan0 >"$2" 2>/dev/null
    return 0
}
start_recording() { # file: candump in the background (stop_recording ends it)
    candump -L vcan0 >"$1" 2>/dev/null &
    CANDUMP=$!
    sleep 0.5
}
stop_recording() {
    kill -INT "$CANDUMP" 2>/dev/null
    wait "$CANDUMP" 2>/dev/null
    return 0
}
exposure() { # unit -> the overall exposure of systemd-analyze security
    systemd-analyze security --no-pager "$1" 2>&1 |
        sed -n 's/^.*Overall exposure level for [^:]*: \([0-9.]*\).*$/\1/p'
}
fail() { # message: ends the check (a subshell) as failed
    echo "FAILED: $*"
    exit 1
}
detail() { printf '%s' "$*" >"$STATE/detail"; } # the text of the PASS/FAIL line
save() { printf '%s' "$2" >"$STATE/$1"; }
load() { cat "$STATE/$1" 2>/dev/null; }

check() { # name function: run one check, print and record PASS/FAIL with its time
    local name=$1 fn=$2 t0 rc dur line text
    if [ -n "${ONLY:-}" ] && ! printf '%s\n' "$name" | grep -Eq -- "$ONLY"; then
        echo "SKIP $name (tools/systemd-vm --only)" | tee -a "$RESULTS"
        return 0
    fi
    rm -f "$STATE/detail"
    t0=$(up)
    echo "--- $name"
    ("$fn") >"$RES/check.out" 2>&1
    rc=$?
    dur=$(since "$t0")
    text=$(cat "$STATE/detail" 2>/dev/null)
    # a check that failed half way must not leave a broken config to the next one
    if [ -f "$GOOD" ] && ! cmp -s "$GOOD" "$CONF"; then cp "$GOOD" "$CONF"; fi
    if [ "$rc" = 0 ]; then
        PASSES=$((PASSES + 1))
        line="PASS $name (${dur} s)${text:+: $text}"
    else
        FAILS=$((FAILS + 1))
        line="FAIL $name (${dur} s)${text:+: $text}"
        sed 's/^/    | /' "$RES/check.out"
        echo "    | journal of $UNIT and $PLAIN, last lines:"
        journalctl --no-pager -q -n 25 -u "$UNIT" -u "$PLAIN" | sed 's/^/    | /'
    fi
    echo "$line"
    echo "$line" >>"$RESULTS"
}

# -- the checks, in the order they run ----------------------------------------------

check_minimal_system() {
    local site m
    [ ! -e /bin/kill ] && [ ! -e /usr/bin/kill ] || fail "a kill binary exists: the reload check would prove nothing"
    if dpkg-query -W -f='${Status}' procps 2>/dev/null | grep -q 'install ok'; then fail "procps is installed"; fi
    site=$(echo /opt/rtrate/venv/lib/python3*/site-packages)
    [ -d "$site/rtrate/_defaults" ] || fail "no rtrate/_defaults in $site"
    for m in filterpy scipy matplotlib; do
        [ ! -e "$site/$m" ] || fail "$m is installed in the gateway venv"
    done
    detail "$(systemctl --version | head -n 1), Debian $(cat /etc/debian_version), no procps (/bin/kill); venv /opt/rtrate/venv ${VENV_MB} MB without filterpy, scipy, matplotlib"
}

check_units_installed_unchanged() {
    local u files
    # systemd/README.md step 4, plus the VM-only drop-in
    install -m 0644 "$RES/units/rtrate.service" "$RES/units/rtrate@.service" /etc/systemd/system/ || return 1
    for u in rtrate.service rtrate@.service; do
        install -D -m 0644 "$RES/vm-timeouts.conf" "/etc/systemd/system/$u.d/vm-timeouts.conf" || return 1
    done
    # the config `rtrate config --write /etc/rtrate` wrote at install time, on vcan0, with
    # the pairing and staleness windows scaled to the sensor log's pace (as the vcan tests)
    sed -i -e 's/^\(  channel: \)can0\b/\1vcan0/' \
        -e "s/^\(  max_skew_s: \)0.002\b/\1$(awk -v k="$SLOWDOWN" 'BEGIN { print 0.002 * k }')/" \
        -e "s/^\(  stale_timeout_s: \)0.005\b/\1$(awk -v k="$SLOWDOWN" 'BEGIN { print 0.005 * k }')/" "$CONF"
    grep -q '^  channel: vcan0' "$CONF" && grep -q "^  dbc: rtrate.dbc" "$CONF" ||
        fail "unexpected /etc/rtrate/rtrate.yaml from rtrate config --write"
    cp "$CONF" "$GOOD"
    systemctl daemon-reload
    for u in rtrate.service rtrate@.service; do
        cmp "/etc/systemd/system/$u" "$RES/units/$u" || fail "$u differs from systemd/$u"
    done
    files=$(systemctl cat "$UNIT" | sed -n 's,^# \(/[^ ]*\)$,\1,p' | tr '\n' ' ')
    [ "$files" = "/etc/systemd/system/rtrate@.service /etc/systemd/system/rtrate@.service.d/vm-timeouts.conf " ] ||
        fail "systemctl cat $UNIT reads: $files"
    files=$(systemctl cat "$PLAIN" | sed -n 's,^# \(/[^ ]*\)$,\1,p' | tr '\n' ' ')
    [ "$files" = "/etc/systemd/system/rtrate.service /etc/systemd/system/rtrate.service.d/vm-timeouts.conf " ] ||
        fail "systemctl cat $PLAIN reads: $files"
    [ "$(prop "$UNIT" TimeoutStartUSec)" = 5min ] || fail "TimeoutStartUSec $(prop "$UNIT" TimeoutStartUSec)"
    out=$(systemd-analyze verify /etc/systemd/system/rtrate.service /etc/systemd/system/rtrate@vcan0.service 2>&1)
    [ -z "$out" ] || fail "systemd-analyze verify: $out"
    systemctl enable "$UNIT" 2>&1 || fail "systemctl enable $UNIT"
    detail "both units byte-identical to systemd/, only drop-in vm-timeouts.conf (TimeoutStartSec=300s); systemd-analyze verify clean; $UNIT enabled"
}

check_start_waits_for_ready() {
    local c t0 pid state first_seen='' START_PID ready_ln running_ln early exec_us active_us
    c=$(cursor)
    trap 'systemd-analyze log-level info' EXIT
    systemd-analyze log-level debug # PID 1 logs each notification and state change
    t0=$(up)
    systemctl start --no-block "$UNIT"
    while :; do
        state=$(prop "$UNIT" ActiveState)/$(prop "$UNIT" SubState)
        pid=$(prop "$UNIT" MainPID)
        if [ "$state" = activating/start ] && [ "$pid" != 0 ] && [ -d "/proc/$pid" ] && [ -z "$first_seen" ]; then
            first_seen=$(since "$t0")
        fi
        [ "$state" = active/running ] && break
        case $state in failed/* | inactive/*) break ;; esac
        awk -v t="$(since "$t0")" 'BEGIN { exit !(t > 300) }' && break
        sleep 0.2
    done
    systemd-analyze log-level info
    [ "$state" = active/running ] || fail "state $state after $(since "$t0") s"
    START_PID=$(prop "$UNIT" MainPID)
    save start_pid "$START_PID"
    [ -n "$first_seen" ] || fail "never saw activating (start) with the daemon's process alive"
    journal_since "$c" _PID=1 >"$RES/start-pid1.log"
    ready_ln=$(grep -n "^$UNIT: Got notification message from PID $START_PID (READY=1" "$RES/start-pid1.log" | head -n 1 | cut -d: -f1)
    running_ln=$(grep -n "^$UNIT: Changed start -> running" "$RES/start-pid1.log" | head -n 1 | cut -d: -f1)
    early=$(grep -c "^$UNIT: Changed .* -> running" "$RES/start-pid1.log")
    [ -n "$ready_ln" ] || fail "PID 1 logged no READY=1 from PID $START_PID"
    [ -n "$running_ln" ] || fail "PID 1 logged no 'Changed start -> running'"
    [ "$ready_ln" -lt "$running_ln" ] || fail "running (line $running_ln) before READY=1 (line $ready_ln)"
    [ "$early" = 1 ] || fail "$early changes to running"
    exec_us=$(prop "$UNIT" ExecMainStartTimestampMonotonic)
    active_us=$(prop "$UNIT" ActiveEnterTimestampMonotonic)
    detail "activating (start) with PID $START_PID alive from ${first_seen} s; PID 1 got READY=1, then start -> running; $(awk -v a="$exec_us" -v b="$active_us" 'BEGIN { printf "%.1f", (b - a) / 1e6 }') s from exec to active"
}

check_status_line() {
    local line
    wait_until 30 test -n "$(prop "$UNIT" StatusText)" || fail "no StatusText"
    line=$(systemctl status --no-pager -n 0 "$UNIT" | sed -n 's/^ *Status: //p')
    case $line in
    \"*"; bus vcan0 up; rx "*) ;;
    *) fail "systemctl status shows Status: $line" ;;
    esac
    detail "Status: ${line:0:110}..."
}

check_keepalive() {
    local n other diag
    record 3 "$RES/keepalive.log"
    n=$(count_id "$RES/keepalive.log" "$BRAKE_RATE")
    diag=$(count_id "$RES/keepalive.log" "$DIAG")
    other=$(statuses "$RES/keepalive.log" | awk '$1 != 2 && $1 != 3 { n += $2 } END { print n + 0 }')
    detail "$n BRAKE_RATE in 3 s ($(status_names "$RES/keepalive.log")), $diag RTRATE_DIAG, no input"
    [ "$n" -ge 10 ] || fail "only $n BRAKE_RATE frames"
    [ "$other" = 0 ] || fail "$other frames claim an estimate without input"
    [ "$diag" -ge 5 ] || fail "only $diag DIAG frames"
}

check_valid_with_canplayer() {
    local t0 valid n sensors played
    played=$(awk '{ split($3, f, "#") } f[1] == "0CFF5080" || f[1] == "0CFF5181" { n++ } END { print n + 0 }' "$RES/sensor.log")
    start_recording "$RES/play.log"
    t0=$(up)
    canplayer -I "$RES/sensor.log" || fail "canplayer failed"
    sleep 1
    stop_recording
    valid=$(status_count "$RES/play.log" 0)
    n=$(count_id "$RES/play.log" "$BRAKE_RATE")
    sensors=$(awk '{ split($3, f, "#") } f[1] == "0CFF5080" || f[1] == "0CFF5181" { n++ } END { print n + 0 }' "$RES/play.log")
    # candump (the recorder, emulated too) may miss some of what canplayer sent
    detail "candump saw $sensors of the $played sensor frames canplayer played in $(since "$t0") s (1/$SLOWDOWN pace); BRAKE_RATE: $(status_names "$RES/play.log")"
    [ "$sensors" -ge 1 ] || fail "candump saw none of the $played sensor frames"
    [ "$valid" -ge 1 ] || fail "no VALID BRAKE_RATE among $n"
}

check_reload_good_config() {
    local pid c t0 rc
    pid=$(prop "$UNIT" MainPID)
    c=$(cursor)
    sed -i 's/^\(  heat_transfer_w_k: \)1.12\b/\11.13/' "$CONF"
    grep -q '^  heat_transfer_w_k: 1.13' "$CONF" || fail "could not edit the config"
    t0=$(up)
    systemctl reload "$UNIT"
    rc=$?
    [ "$rc" = 0 ] || fail "systemctl reload exited $rc"
    wait_until 300 journal_has "$c" "configuration reloaded from $CONF" -u "$UNIT" ||
        fail "no 'configuration reloaded' in the journal"
    wait_until 60 is_state "$UNIT" active/running || fail "not back to active (running)"
    [ "$(prop "$UNIT" MainPID)" = "$pid" ] || fail "PID changed from $pid to $(prop "$UNIT" MainPID)"
    cp "$CONF" "$GOOD"
    detail "same PID $pid; 'configuration reloaded from $CONF' after $(since "$t0") s (ExecReload: /bin/sh's builtin kill)"
}

check_reload_bad_config() {
    local pid t0 line n
    local text="reload rejected, keeping the running configuration: device.tube_lenght_m" n0
    pid=$(prop "$UNIT" MainPID)
    n0=$(err_count "$UNIT" "$text")
    sed 's/^\(  \)tube_length_m:/\1tube_lenght_m:/' "$GOOD" >"$CONF"
    t0=$(up)
    systemctl reload "$UNIT" || fail "systemctl reload failed"
    wait_until 300 err_more "$UNIT" "$text" "$n0" ||
        fail "journalctl -p err shows no reload rejection naming device.tube_lenght_m"
    line=$(err_journal "$UNIT" | grep -F "$text" | tail -n 1)
    wait_until 60 is_state "$UNIT" active/running || fail "not back to active (running)"
    [ "$(prop "$UNIT" MainPID)" = "$pid" ] || fail "PID changed from $pid to $(prop "$UNIT" MainPID)"
    record 2 "$RES/after-bad-reload.log"
    n=$(count_id "$RES/after-bad-reload.log" "$BRAKE_RATE")
    cp "$GOOD" "$CONF"
    detail "same PID $pid, still sending ($n BRAKE_RATE in 2 s); journalctl -p err after $(since "$t0") s: ${line:0:120}"
    [ "$n" -ge 5 ] || fail "only $n BRAKE_RATE frames after the rejected reload"
}

check_sigkill_restarts() {
    local pid n0 c t0
    pid=$(prop "$UNIT" MainPID)
    n0=$(prop "$UNIT" NRestarts)
    c=$(cursor)
    t0=$(up)
    kill -KILL "$pid"
    wait_until 300 running_not "$UNIT" "$pid" || fail "not restarted"
    journal_has "$c" "Main process exited, code=killed, status=9/KILL" -u "$UNIT" || fail "no KILL exit in the journal"
    [ "$(prop "$UNIT" NRestarts)" = $((n0 + 1)) ] || fail "NRestarts $n0 -> $(prop "$UNIT" NRestarts)"
    detail "status=9/KILL; restarted as PID $(prop "$UNIT" MainPID) after $(since "$t0") s; NRestarts $n0 -> $((n0 + 1))"
}

check_watchdog_restarts() {
    local pid n0 t0 t_wd how WD_CURSOR
    pid=$(prop "$UNIT" MainPID)
    n0=$(prop "$UNIT" NRestarts)
    WD_CURSOR=$(cursor)
    save watchdog_cursor "$WD_CURSOR"
    err_journal "$UNIT" >"$STATE/err-before"
    save err_fatal "$(grep -c '^Fatal Python error: Aborted' "$STATE/err-before")"
    save err_frames "$(grep -c '^  File "' "$STATE/err-before")"
    save err_threads "$(grep -c '^Thread 0x\|^Current thread 0x' "$STATE/err-before")"
    t0=$(up)
    kill -STOP "$pid"
    wait_until 60 journal_has "$WD_CURSOR" "Watchdog timeout" -u "$UNIT" || fail "no watchdog timeout within 60 s"
    t_wd=$(since "$t0")
    wait_until 300 running_not "$UNIT" "$pid" || fail "not restarted"
    how=$(journal_since "$WD_CURSOR" -u "$UNIT" | grep -m1 -o "Main process exited, code=[a-z]*, status=[0-9]*/[A-Z]*")
    case $how in *"status=6/ABRT") ;; *) fail "exit after the watchdog: $how" ;; esac
    [ "$(prop "$UNIT" NRestarts)" = $((n0 + 1)) ] || fail "NRestarts $n0 -> $(prop "$UNIT" NRestarts)"
    detail "'$(journal_since "$WD_CURSOR" -u "$UNIT" | grep -m1 -o 'Watchdog timeout[^!]*!')' ${t_wd} s after SIGSTOP; ${how#Main process exited, }; restarted as PID $(prop "$UNIT" MainPID) after $(since "$t0") s"
}

check_watchdog_dump_at_err() {
    local c n0 n f0 f t0 t
    c=$(load watchdog_cursor)
    [ -n "$c" ] || fail "the watchdog check did not run"
    journal_since "$c" -u "$UNIT" -o cat >"$RES/watchdog-all.log"
    grep -q "^Fatal Python error: Aborted" "$RES/watchdog-all.log" || fail "no faulthandler dump in the journal"
    # journalctl -p err of the whole boot, against the counts before SIGSTOP
    err_journal "$UNIT" >"$RES/watchdog-err.log"
    n0=$(load err_fatal) f0=$(load err_frames) t0=$(load err_threads)
    n=$(grep -c '^Fatal Python error: Aborted' "$RES/watchdog-err.log")
    f=$(grep -c '^  File "' "$RES/watchdog-err.log")
    t=$(grep -c '^Thread 0x\|^Current thread 0x' "$RES/watchdog-err.log")
    detail "journalctl -p err: 'Fatal Python error: Aborted' with $((t - t0)) thread stacks, $((f - f0)) frames"
    [ "$n" -gt "$n0" ] || fail "the dump's first line is not at err priority"
    [ "$f" -gt "$f0" ] && [ "$t" -gt "$t0" ] || fail "the dump's stack lines are not at err priority"
}

check_realtime_drop_in() {
    local pid task n=0 bad=0 fields RT_SCORE
    install -D -m 0644 "$RES/units/rtrate-realtime.conf" /etc/systemd/system/rtrate@.service.d/realtime.conf
    systemctl daemon-reload
    systemctl restart "$UNIT" || fail "restart with realtime.conf failed"
    pid=$(prop "$UNIT" MainPID)
    for task in /proc/"$pid"/task/*; do
        # fields after the ")" that ends comm: 3 is state, so rt_priority (40) is $38, policy (41) $39
        fields=$(sed 's/^.*) //' "$task/stat" | awk '{ print $38, $39 }')
        n=$((n + 1))
        [ "$fields" = "50 1" ] || { bad=$((bad + 1)); echo "task ${task##*/}: rt_priority/policy $fields"; }
    done
    RT_SCORE=$(exposure "$UNIT")
    save realtime_exposure "$RT_SCORE"
    rm -f /etc/systemd/system/rtrate@.service.d/realtime.conf
    systemctl daemon-reload
    detail "PID $pid: $((n - bad)) of $n threads SCHED_FIFO 50 ($(chrt -p "$pid" | tr '\n' ' ' | sed 's/  */ /g'))"
    [ "$n" -ge 1 ] && [ "$bad" = 0 ] || fail "$bad of $n threads not SCHED_FIFO 50"
}

check_interface_binding() {
    local pid t0 t_stop result
    pid=$(prop "$UNIT" MainPID)
    t0=$(up)
    ip link del dev vcan0 || fail "ip link del vcan0"
    wait_until 60 is_state "$UNIT" inactive/dead ||
        fail "not stopped when vcan0 went away: $(prop "$UNIT" ActiveState)/$(prop "$UNIT" SubState)"
    t_stop=$(since "$t0")
    result=$(prop "$UNIT" Result)
    t0=$(up)
    ip link add dev vcan0 type vcan && ip link set up dev vcan0 || fail "cannot re-create vcan0"
    wait_until 300 running_not "$UNIT" "$pid" || fail "not started again when vcan0 came back"
    detail "vcan0 deleted: stopped after $t_stop s (Result=$result); re-created: started again as PID $(prop "$UNIT" MainPID) after $(since "$t0") s"
    [ "$result" = success ] || fail "Result=$result"
}

check_stop_sends_not_available() {
    local t0 last n
    start_recording "$RES/stop.log"
    t0=$(up)
    systemctl stop "$UNIT" || fail "systemctl stop failed"
    local took
    took=$(since "$t0")
    sleep 0.5
    stop_recording
    last=$(awk -v id="$BRAKE_RATE" '{ split($3, f, "#") } f[1] == id { d = f[2] } END { print d }' "$RES/stop.log")
    n=$(count_id "$RES/stop.log" "$BRAKE_RATE")
    detail "last of $n BRAKE_RATE frames: $last (RATE_Status ${last:9:1}); stop took $took s; Result=$(prop "$UNIT" Result), exit status $(prop "$UNIT" ExecMainStatus)"
    [ "${last:9:1}" = F ] || fail "the last BRAKE_RATE is not NOT_AVAILABLE (15)"
    [ "$(prop "$UNIT" Result)" = success ] && [ "$(prop "$UNIT" ExecMainStatus)" = 0 ] ||
        fail "not an orderly stop within TimeoutStopSec"
}

check_config_error_is_78_without_restart() {
    local c n1 pid1 line e0
    e0=$(err_count "$UNIT" "rtrate: config error: device.tube_lenght_m")
    sed 's/^\(  \)tube_length_m:/\1tube_lenght_m:/' "$GOOD" >"$CONF"
    c=$(cursor)
    if systemctl start "$UNIT" 2>/dev/null; then fail "start succeeded with a broken config"; fi
    wait_until 300 is_state "$UNIT" failed/failed || fail "state $(prop "$UNIT" ActiveState)/$(prop "$UNIT" SubState)"
    [ "$(prop "$UNIT" ExecMainStatus)" = 78 ] || fail "exit status $(prop "$UNIT" ExecMainStatus)"
    systemctl status --no-pager --full -n 0 "$UNIT" >"$STATE/status.txt"
    # systemd 252's status prints the number; PID 1's log line names it (EX_CONFIG)
    grep -q "Main PID: .*(code=exited, status=78" "$STATE/status.txt" ||
        { cat "$STATE/status.txt"; fail "systemctl status lacks status=78"; }
    journal_has "$c" "Main process exited, code=exited, status=78/CONFIG" -u "$UNIT" ||
        fail "no 'status=78/CONFIG' in the journal"
    n1=$(prop "$UNIT" NRestarts)
    pid1=$(prop "$UNIT" ExecMainPID)
    sleep 5 # five RestartSec=1s
    is_state "$UNIT" failed/failed && [ "$(prop "$UNIT" ExecMainPID)" = "$pid1" ] &&
        [ "$(prop "$UNIT" NRestarts)" = "$n1" ] || fail "restarted after exit 78"
    if journal_has "$c" "Scheduled restart job" -u "$UNIT"; then fail "a restart was scheduled"; fi
    wait_until 30 err_more "$UNIT" "rtrate: config error: device.tube_lenght_m" "$e0" ||
        fail "journalctl -p err does not name device.tube_lenght_m"
    line=$(err_journal "$UNIT" | grep -F "rtrate: config error: device.tube_lenght_m" | tail -n 1)
    cp "$GOOD" "$CONF"
    systemctl reset-failed "$UNIT"
    detail "'Main process exited, code=exited, status=78/CONFIG' (systemctl status: status=78), not restarted within 5 s; journalctl -p err: ${line:0:130}"
}

check_plain_unit() {
    local n t0
    t0=$(up)
    systemctl start "$PLAIN" || fail "systemctl start $PLAIN failed"
    is_state "$PLAIN" active/running || fail "$PLAIN: $(prop "$PLAIN" ActiveState)"
    wait_until 30 test -n "$(prop "$PLAIN" StatusText)" || fail "no StatusText"
    record 2 "$RES/plain.log"
    n=$(count_id "$RES/plain.log" "$BRAKE_RATE")
    systemctl stop "$PLAIN" || fail "stop failed"
    detail "active after $(since "$t0") s on the config's channel vcan0, $n BRAKE_RATE in 2 s; stopped: Result=$(prop "$PLAIN" Result), exit status $(prop "$PLAIN" ExecMainStatus)"
    [ "$n" -ge 5 ] || fail "only $n BRAKE_RATE frames"
    [ "$(prop "$PLAIN" Result)" = success ] || fail "Result=$(prop "$PLAIN" Result)"
}

check_exposure() {
    local a b RT_SCORE
    RT_SCORE=$(load realtime_exposure)
    a=$(exposure "$PLAIN")
    b=$(exposure "$UNIT")
    detail "systemd-analyze security: $PLAIN $a, $UNIT $b, $UNIT + realtime.conf ${RT_SCORE:-?} (limit 1.5)"
    for s in "$a" "$b" "$RT_SCORE"; do
        [ -n "$s" ] && awk -v s="$s" 'BEGIN { exit !(s <= 1.5) }' || fail "exposure '$s' above 1.5 or missing"
    done
}

# -- run ------------------------------------------------------------------------------
state=$(systemctl is-system-running --wait 2>&1)
echo "boot: system $state after $(up) s of guest uptime"
if [ "$state" != running ]; then systemctl --failed --no-pager --no-legend | sed 's/^/    failed unit: /'; fi
check "minimal system" check_minimal_system
check "units installed unchanged" check_units_installed_unchanged
check "start: active only after READY=1" check_start_waits_for_ready
check "systemctl status shows STATUS=" check_status_line
check "keep-alive on vcan0" check_keepalive
check "canplayer input: VALID BRAKE_RATE" check_valid_with_canplayer
check "reload, good config: same PID, applied" check_reload_good_config
check "reload, bad config: same PID, old kept, err" check_reload_bad_config
check "SIGKILL: restarted" check_sigkill_restarts
check "SIGSTOP: watchdog timeout, restarted" check_watchdog_restarts
check "watchdog: faulthandler dump at err" check_watchdog_dump_at_err
check "realtime drop-in: SCHED_FIFO" check_realtime_drop_in
check "vcan0 deleted/re-created: stop/start" check_interface_binding
check "stop: NOT_AVAILABLE last" check_stop_sends_not_available
check "broken config: 78/CONFIG, no restart, err" check_config_error_is_78_without_restart
check "rtrate.service: start, frames, stop" check_plain_unit
check "systemd-analyze security <= 1.5" check_exposure
echo "SUMMARY pass=$PASSES fail=$FAILS" | tee -a "$RESULTS"
[ "$FAILS" = 0 ]
