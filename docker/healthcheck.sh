#!/bin/bash
# portalfarm-healthcheck: the health probe of the portalfarm image, for every
# role, with nothing but bash (the slim image has no curl) for http://, and
# `portalfarm health` (the binary's own client) for https://.
#
#   portalfarm-healthcheck          the role's own check (Docker HEALTHCHECK,
#                                   worker readiness): serve and coordinator:
#                                   GET /healthz on the address they listen on;
#                                   worker: GET /healthz of its coordinator;
#                                   one-off commands (render, submit,
#                                   converge...): healthy
#   portalfarm-healthcheck --alive  the portalfarm process exists and is
#                                   neither stopped nor a zombie (worker
#                                   liveness: it has no HTTP port of its own)
#   portalfarm-healthcheck URL      GET URL answers 200
#
# The role and its --addr / --coordinator / --tls-cert / --ca-cert flags are
# read from the command line of PID 1 (PORTALFARM_HEALTHCHECK_PID names
# another process); a flag missing there falls back to PORTALFARM_ADDR /
# PORTALFARM_COORDINATOR / PORTALFARM_TLS_CERT / PORTALFARM_CA_CERT and then
# to the binary's defaults, as portalfarm itself resolves them. A server with
# TLS is probed on https:// without checking its certificate (it is this
# container's own process, on loopback: liveness, not identity); a worker's
# https:// coordinator is checked against --ca-cert or the system's roots.
# Exit status 0 = healthy, 1 = unhealthy (with the reason on stderr).
set -euo pipefail

timeout_s=${PORTALFARM_HEALTHCHECK_TIMEOUT:-4}
pid=${PORTALFARM_HEALTHCHECK_PID:-1}

# Bound the whole check (a connect to an unreachable host can hang).
if [[ -z ${_PORTALFARM_HEALTHCHECK_TIMED:-} ]] && command -v timeout >/dev/null; then
    _PORTALFARM_HEALTHCHECK_TIMED=1 exec timeout "$timeout_s" bash "$0" "$@"
fi

die() {
    echo "portalfarm-healthcheck: $*" >&2
    exit 1
}

# https_get URL [ARGS...]: `portalfarm health URL ARGS...` (bash has no TLS).
https_get() {
    local bin
    if [[ ${cmdline[0]:-} == */portalfarm && -x ${cmdline[0]} ]]; then
        bin=${cmdline[0]}
    else
        bin=$(command -v portalfarm) || die "an https:// probe needs the portalfarm binary: $1"
    fi
    RUST_LOG=off "$bin" health "$@" --timeout "$timeout_s" || exit 1
}

# http_get URL [ARGS...]: succeeds when URL answers HTTP 200 (ARGS: for an
# https:// URL, `portalfarm health` flags).
http_get() {
    local url=$1 rest hostport host port path status
    if [[ $url == https://* ]]; then
        https_get "$@"
        return
    fi
    [[ $url == http://* ]] || die "only http:// and https:// URLs are supported: $url"
    rest=${url#http://}
    hostport=${rest%%/*}
    if [[ $rest == */* ]]; then path=/${rest#*/}; else path=/; fi
    hostport=${hostport##*@}
    if [[ $hostport == \[*\]* ]]; then
        host=${hostport%%]*}
        host=${host#[}
        port=${hostport#*]}
        port=${port#:}
    elif [[ $hostport == *:* ]]; then
        host=${hostport%:*}
        port=${hostport##*:}
    else
        host=$hostport
        port=80
    fi
    port=${port:-80}
    exec 3<>"/dev/tcp/$host/$port" || die "cannot connect to $host:$port ($url)"
    printf 'GET %s HTTP/1.1\r\nHost: %s\r\nConnection: close\r\n\r\n' "$path" "$hostport" >&3
    IFS= read -r -t "$timeout_s" status <&3 || die "no answer from $url"
    exec 3<&-
    status=${status%$'\r'}
    [[ $status =~ ^HTTP/1\.[01]\ 200( |$) ]] || die "$url answered: $status"
}

# local_url ADDR SCHEME: a listen address as a URL to reach it from inside
# the container.
local_url() {
    local addr=$1 scheme=$2 host port
    port=${addr##*:}
    host=${addr%:*}
    case $host in
        0.0.0.0) host=127.0.0.1 ;;
        "[::]") host="[::1]" ;;
    esac
    echo "$scheme://$host:$port"
}

cmdline=()
if [[ -r /proc/$pid/cmdline ]]; then
    mapfile -d '' -t cmdline </proc/"$pid"/cmdline
fi

# flag NAME: the value of --NAME on the process's command line, if any.
flag() {
    local i a
    for ((i = 0; i < ${#cmdline[@]}; i++)); do
        a=${cmdline[i]}
        if [[ $a == "--$1" ]] && ((i + 1 < ${#cmdline[@]})); then
            echo "${cmdline[i + 1]}"
            return 0
        elif [[ $a == "--$1="* ]]; then
            echo "${a#*=}"
            return 0
        fi
    done
    return 1
}

case ${1:-} in
    "")
        role=
        for a in "${cmdline[@]}"; do
            case $a in
                serve | coordinator | worker | submit | render | convert | converge | health)
                    role=$a
                    break
                    ;;
            esac
        done
        case $role in
            serve | coordinator)
                addr=$(flag addr) || addr=${PORTALFARM_ADDR:-127.0.0.1:8080}
                cert=$(flag tls-cert) || cert=${PORTALFARM_TLS_CERT:-}
                if [[ -n $cert ]]; then
                    http_get "$(local_url "$addr" https)/healthz" --insecure-loopback
                else
                    http_get "$(local_url "$addr" http)/healthz"
                fi
                ;;
            worker)
                coord=$(flag coordinator) || coord=${PORTALFARM_COORDINATOR:-}
                [[ -n $coord ]] || die "worker without --coordinator or PORTALFARM_COORDINATOR"
                if ca=$(flag ca-cert); then
                    http_get "${coord%/}/healthz" --ca-cert "$ca"
                else
                    http_get "${coord%/}/healthz"
                fi
                ;;
            "")
                # No portalfarm process found: say so, unless it is not us.
                [[ ${#cmdline[@]} -gt 0 ]] || die "no process $pid"
                die "process $pid is not a portalfarm server or worker: ${cmdline[*]}"
                ;;
            *) ;; # one-off commands have nothing to probe
        esac
        ;;
    --alive)
        [[ -r /proc/$pid/stat ]] || die "no process $pid"
        read -r stat </proc/"$pid"/stat
        state=${stat##*) }
        state=${state%% *}
        case $state in
            Z | X | T | t) die "process $pid is in state $state" ;;
        esac
        [[ ${cmdline[0]:-} == *portalfarm* || ${cmdline[*]} == *" portalfarm "* ]] ||
            die "process $pid is not portalfarm: ${cmdline[*]}"
        ;;
    http://* | https://*)
        http_get "$1"
        ;;
    -h | --help)
        sed -n '2,25s/^# \{0,1\}//p' "$0"
        ;;
    *)
        die "usage: portalfarm-healthcheck [--alive | URL]"
        ;;
esac
